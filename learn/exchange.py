"""Extra exchanged state in messages: what the roles do with an objective's extra tensors.

An objective may exchange tensors beside the backbone (:attr:`learn.method.Objective.extra_state`:
SCAFFOLD's control variates, gradient tracking's tracker). They ride in the same signed
message as the model, under their own names, so they are signed, checked for shape and
finiteness, and counted in the message's bytes like every other tensor; a message that lacks
them, or carries them with the wrong shapes, fails strict decoding (``wrong_shape``). The wire
never knows what they are; the objective never knows how they travel.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from torch import nn

from fedcdl.learn.aggregate import Robustness
from fedcdl.learn.method import objective_class

State = Mapping[str, np.ndarray]
Specs = dict[str, tuple[str, tuple[int, ...]]]


def extra_specs(algo: str, module: nn.Module) -> Specs:
    """name -> (dtype, shape) of the extra tensors of a run's messages ({}: none)."""
    return objective_class(algo).extra_specs(module)


def with_extra(specs: Specs, extra: Specs) -> Specs:
    """The expected shapes of a message carrying the model (``specs``) and the extra tensors."""
    clash = set(specs) & set(extra)
    if clash:
        raise ValueError(f"extra exchanged tensors clash with model tensors: {sorted(clash)[:3]}")
    return {**specs, **extra}


def join(model: State, extra: State) -> dict[str, np.ndarray]:
    """One message's tensors: the model's and the extra ones (names never clash)."""
    clash = set(model) & set(extra)
    if clash:
        raise ValueError(f"extra exchanged tensors clash with model tensors: {sorted(clash)[:3]}")
    return {**model, **extra}


def split(tensors: State, extra: Mapping[str, object]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(model tensors, extra tensors) of a decoded message, by the names in ``extra``."""
    model = {name: value for name, value in tensors.items() if name not in extra}
    return model, {name: tensors[name] for name in extra if name in tensors}


def server_rule(algo: str, extra: Specs, silos: int, robustness: Robustness = Robustness()):
    """The SFL server's half of the run's extra state (e.g. SCAFFOLD's c), or None."""
    rule = objective_class(algo).server_rule
    return None if rule is None or not extra else rule(extra, silos, robustness)
