"""What a run may name and what each name needs, checked without importing torch.

The launcher checks a run's settings here before it starts any process: importing torch
would cost it ~2.7 s of start-up and ~190 MB, and it never trains. The methods are the
registry's (learn/method.py: each method module says its modes, settings and needs); the
model and codec names are pinned to the registries that implement them
(``learn.models.MODELS``, ``learn.compression.UPDATE_CODECS``) by tests/learn/test_catalog.py.
"""

from __future__ import annotations

from typing import Any

from fedcdl.learn.aggregate import AGGREGATORS
from fedcdl.learn.method import check_tables, method, settings_of
from fedcdl.runtime.settings import ConfigError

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
    found = method(config.algo)
    check_tables(config)
    if config.model not in MODELS:
        raise ConfigError(f"[run] model: {config.model!r} is not one of {sorted(MODELS)}")
    why = found.needs_features(config, settings_of(config))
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
    if config.mode not in found.modes:
        raise ConfigError(f"[run] algo: {config.algo!r} runs in mode {' or '.join(found.modes)}, "
                          f"not {config.mode}")
    if found.server_step is not None and config.train.codec != "raw":
        raise ConfigError(f"[train] codec: {config.algo}'s server step needs whole updates; "
                          f"codec {config.train.codec!r} sends compressed deltas")
    if found.extra_state and config.train.codec != "raw":
        raise ConfigError(f"[train] codec: {config.train.codec!r} would ternarise {config.algo}'s "
                          f"{found.extra_state} tensors; use codec raw")
    if config.train.codec != "raw" and config.mode != "sfl":
        raise ConfigError(f"[train] codec: {config.train.codec!r} compresses server-based FL's updates "
                          f"(STAR): use mode sfl, not {config.mode}")
