"""The coordinator's roles by ``[run] mode``: the SFL server, the DFL observer."""

from __future__ import annotations

from fedcdl.coordinator.base import Coordinator
from fedcdl.coordinator.observer import DflObserver
from fedcdl.coordinator.server import SflServer

COORDINATOR_ROLES: dict[str, type[Coordinator]] = {"dfl": DflObserver, "sfl": SflServer}


def coordinator_role(mode: str) -> type[Coordinator]:
    try:
        return COORDINATOR_ROLES[mode]
    except KeyError:
        raise ValueError(f"[run] mode {mode!r} has no coordinator process (one of {sorted(COORDINATOR_ROLES)})") from None
