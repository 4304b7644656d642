"""The silo roles by ``[run] mode``: a new federated scheme plugs in here."""

from __future__ import annotations

from fedcdl.silo.base import SiloRole
from fedcdl.silo.dfl import DflSilo
from fedcdl.silo.sfl import SflSilo

SILO_ROLES: dict[str, type[SiloRole]] = {"dfl": DflSilo, "sfl": SflSilo}


def silo_role(mode: str) -> type[SiloRole]:
    try:
        return SILO_ROLES[mode]
    except KeyError:
        raise ValueError(f"[run] mode {mode!r} has no silo processes (one of {sorted(SILO_ROLES)})") from None
