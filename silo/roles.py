"""The silo roles by ``[run] mode``: a new federated scheme plugs in here."""

from __future__ import annotations

from silo.base import SiloRole
from silo.dfl import DflSilo
from silo.sfl import SflSilo

SILO_ROLES: dict[str, type[SiloRole]] = {"dfl": DflSilo, "sfl": SflSilo}


def silo_role(mode: str) -> type[SiloRole]:
    try:
        return SILO_ROLES[mode]
    except KeyError:
        raise ValueError(f"[run] mode {mode!r} has no silo processes (one of {sorted(SILO_ROLES)})") from None


def check_methods(config) -> None:
    """The run's algorithm, model and codec exist and fit its mode; ConfigError names the key.

    The settings file checks types and ranges; which methods exist is the registries' say."""
    from runtime.settings import ConfigError
    from silo.compression import UPDATE_CODECS
    from silo.models import MODELS
    from silo.objectives import OBJECTIVES

    if config.algo not in OBJECTIVES:
        raise ConfigError(f"[run] algo: {config.algo!r} is not one of {sorted(OBJECTIVES)}")
    if config.model not in MODELS:
        raise ConfigError(f"[run] model: {config.model!r} is not one of {sorted(MODELS)}")
    OBJECTIVES[config.algo].check_config(config)  # e.g. features the model must expose
    if config.train.codec not in UPDATE_CODECS:
        raise ConfigError(f"[train] codec: {config.train.codec!r} is not one of {sorted(UPDATE_CODECS)}")
    from silo.aggregate import AGGREGATORS
    from silo.precision import check_precision

    check_precision(config.train.precision)  # fail in the launcher, not in every silo process

    if config.train.aggregator not in AGGREGATORS:
        raise ConfigError(f"[train] aggregator: {config.train.aggregator!r} is not one of {list(AGGREGATORS)}")
    if config.train.aggregator != "mean" and config.train.codec != "raw":
        raise ConfigError(f"[train] aggregator: {config.train.aggregator!r} needs whole updates; "
                          f"codec {config.train.codec!r} sends compressed deltas")
    # methods that exchange extra state (SCAFFOLD, gradient tracking) fit one mode and whole messages
    objective = OBJECTIVES[config.algo]
    if config.mode not in objective.modes:
        raise ConfigError(f"[run] algo: {config.algo!r} runs in mode {' or '.join(objective.modes)}, "
                          f"not {config.mode}")
    if objective.extra_state and config.train.codec != "raw":
        raise ConfigError(f"[train] codec: {config.train.codec!r} would ternarise {config.algo}'s "
                          f"{objective.extra_state} tensors; use codec raw")
    if config.train.codec != "raw" and config.mode != "sfl":
        raise ConfigError(f"[train] codec: {config.train.codec!r} compresses server-based FL's updates "
                          f"(STAR): use mode sfl, not {config.mode}")
