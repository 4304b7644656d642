"""The methods a run may name and what each needs, without importing torch.

The launcher checks a run's settings here before it starts any process: importing torch
would cost it ~2.7 s of start-up and ~190 MB, and it never trains. The registries that
implement the names (``learn.objectives.OBJECTIVES``, ``learn.models.MODELS``,
``learn.compression.UPDATE_CODECS``) are pinned to this catalog by tests/learn/test_catalog.py,
so a method added to one and not the other fails there. A new method declares here what a
launcher can check about it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from fedcdl.runtime.settings import ConfigError
from fedcdl.learn.aggregate import AGGREGATORS
from fedcdl.learn.drift import CONTROL, TRACKER


def _no_features(config: Any) -> str:
    return ""


@dataclass(frozen=True)
class Method:
    """What a local objective asks of a run."""

    modes: tuple[str, ...] = ("cll", "sfl", "dfl")  # the run modes it makes sense in
    extra_state: str = ""  # prefix of the tensors it exchanges beside the backbone; "": none
    needs_features: Callable[[Any], str] = field(default=_no_features)
    """The setting that needs the model's features before the head, as the error names it; "": none."""


OBJECTIVES: dict[str, Method] = {
    "plain": Method(),
    "fedprox": Method(),
    "cdl": Method(needs_features=lambda c: "" if c.train.cdl_on == "output" else f"[train] cdl_on = {c.train.cdl_on!r}"),
    "moon": Method(needs_features=lambda c: "[run] algo = 'moon'"),
    "scaffold": Method(modes=("sfl",), extra_state=CONTROL),
    "tracking": Method(modes=("dfl",), extra_state=TRACKER),
}

MODELS = ("dronet", "fadnet", "mobilenet_v2", "vgg16", "inception_v3")
MODELS_WITH_FEATURES = ("dronet", "fadnet")  # expose forward_with_representation: the vector the head reads
UPDATE_CODECS = ("raw", "stc")


def require_features(model: str, why: str) -> None:
    """Refuse a model whose head reads no feature vector we can take (one line)."""
    if model not in MODELS_WITH_FEATURES:
        raise ConfigError(f"{why} needs the features before the head; model {model!r} does not expose them "
                          f"(models that do: {', '.join(MODELS_WITH_FEATURES)})")


def check_methods(config: Any) -> None:
    """The run's algorithm, model and codec exist and fit its mode; ConfigError names the key.

    The settings file checks types and ranges; which methods exist is the catalog's say."""
    if config.algo not in OBJECTIVES:
        raise ConfigError(f"[run] algo: {config.algo!r} is not one of {sorted(OBJECTIVES)}")
    if config.model not in MODELS:
        raise ConfigError(f"[run] model: {config.model!r} is not one of {sorted(MODELS)}")
    method = OBJECTIVES[config.algo]
    why = method.needs_features(config)
    if why:
        require_features(config.model, why)
    if config.train.codec not in UPDATE_CODECS:
        raise ConfigError(f"[train] codec: {config.train.codec!r} is not one of {sorted(UPDATE_CODECS)}")
    if config.train.precision != "fp32":  # whether this machine runs bf16 is torch's to say
        from fedcdl.learn.precision import check_precision

        check_precision(config.train.precision)  # fail in the launcher, not in every silo process
    if config.train.aggregator not in AGGREGATORS:
        raise ConfigError(f"[train] aggregator: {config.train.aggregator!r} is not one of {list(AGGREGATORS)}")
    if config.train.aggregator != "mean" and config.train.codec != "raw":
        raise ConfigError(f"[train] aggregator: {config.train.aggregator!r} needs whole updates; "
                          f"codec {config.train.codec!r} sends compressed deltas")
    # methods that exchange extra state (SCAFFOLD, gradient tracking) fit one mode and whole messages
    if config.mode not in method.modes:
        raise ConfigError(f"[run] algo: {config.algo!r} runs in mode {' or '.join(method.modes)}, "
                          f"not {config.mode}")
    if method.extra_state and config.train.codec != "raw":
        raise ConfigError(f"[train] codec: {config.train.codec!r} would ternarise {config.algo}'s "
                          f"{method.extra_state} tensors; use codec raw")
    if config.train.codec != "raw" and config.mode != "sfl":
        raise ConfigError(f"[train] codec: {config.train.codec!r} compresses server-based FL's updates "
                          f"(STAR): use mode sfl, not {config.mode}")
