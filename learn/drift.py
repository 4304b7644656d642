"""Methods against client drift that exchange extra state: SCAFFOLD (SFL) and gradient tracking (DFL).

The arithmetic only, on named float32 numpy arrays or torch tensors; no transport, no roles.
The local objectives that use it are learn/methods/scaffold.py and learn/methods/tracking.py,
on :class:`DriftCorrected` (their shared local step); docs/METHODS.md writes out the equations.

- SCAFFOLD (Karimireddy et al., "SCAFFOLD: Stochastic Controlled Averaging for Federated
  Learning", ICML 2020, Algorithm 1): each local step follows g - c_i + c; after K steps a
  client's control variate becomes (option II) c_i+ = c_i - c + (x - y_i) / (K lr); the server
  averages the models and sets c <- c + (|S|/N) mean_{i in S} (c_i+ - c_i).
- Gradient tracking (Pu and Nedic, "Distributed stochastic gradient tracking methods", Math.
  Prog. 2021, DSGT, in its adapt-then-combine form, with u local steps on a frozen correction
  as in K-GT, Liu et al. 2023): y_i <- sum_j A_ij (y_j + g_j^new - g_j^old); the local direction
  is g + (y_i - g_i^old).

Both exchange one tensor per trainable parameter beside the backbone, named
``<prefix>/<parameter name>`` (:data:`CONTROL`, :data:`TRACKER`). BN running statistics have
no control variate or tracker: they are not gradients; they travel and are averaged as always.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from fedcdl.learn.aggregate import Robustness, clipped, coordinatewise, weighted_sum
from fedcdl.learn.method import torch
from fedcdl.learn.methods.plain import Plain

State = Mapping[str, np.ndarray]
CONTROL = "control"   # SCAFFOLD: delta c_i upstream, c downstream
TRACKER = "tracker"   # gradient tracking: the pre-mix tracker y_i + g_new - g_old


def local_gradient_estimate(start, end, correction, steps: int, lr: float):
    """(x - y) / (K lr) - (correction): the mean raw gradient of K plain-SGD steps that followed
    g + correction from x to y (exact for SGD without weight decay). Works on tensors or arrays."""
    return (start - end) / (steps * lr) - correction


def scaffold_client_control(client_control, server_control, start, end, steps: int, lr: float):
    """SCAFFOLD option II (Algorithm 1, line 12): c_i+ = c_i - c + (x - y_i) / (K lr)."""
    return client_control - server_control + (start - end) / (steps * lr)


def scaffold_server_control(server_control: State, deltas: Mapping[int, State], silos: int,
                            robustness: Robustness = Robustness()) -> dict[str, np.ndarray]:
    """SCAFFOLD's server (Algorithm 1, line 17): c <- c + (|S|/N) * mean_{i in S} delta c_i.

    The mean is unweighted (every client's c_i counts once in c = mean_i c_i), over the silos
    heard this round, in ascending id order; under a robust aggregator it is the coordinate-wise
    median / trimmed mean of the deltas, or their mean after clipping each towards 0."""
    if not deltas:
        return {name: np.array(value, dtype=np.float32, copy=True) for name, value in server_control.items()}
    heard = len(deltas)
    if robustness.rule in ("median", "trimmed_mean"):
        mean = coordinatewise(deltas, robustness.rule, robustness.trim_fraction)
    else:
        inputs = dict(deltas)
        if robustness.rule == "clip":
            zero = {name: np.zeros_like(value, dtype=np.float32) for name, value in server_control.items()}
            inputs = clipped(inputs, zero, robustness)
        mean = weighted_sum(inputs, {j: 1.0 / heard for j in inputs})
    share = np.float32(heard / silos)
    return {name: np.add(server_control[name], share * mean[name], dtype=np.float32) for name in server_control}


def tracker_before_mixing(tracker, new_gradient, old_gradient):
    """DSGT's tracker update before the combine step: y_i + g_i^new - g_i^old."""
    return tracker + new_gradient - old_gradient


class ScaffoldServer:
    """The SFL server's half of SCAFFOLD: the server control variate c (zero at the start),
    sent with every global model and updated from the silos' delta c_i each round."""

    def __init__(self, specs: Mapping[str, tuple[str, tuple[int, ...]]], silos: int,
                 robustness: Robustness = Robustness()) -> None:
        self.silos = silos
        self.robustness = robustness
        self.control = {name: np.zeros(shape, dtype=np.float32) for name, (_, shape) in specs.items()}

    def broadcast(self) -> dict[str, np.ndarray]:
        """The extra tensors of the global message: c."""
        return self.control

    def aggregate(self, extras: Mapping[int, State]) -> None:
        """c <- c + (|S|/N) mean delta c_i over the silos heard (``extras``: id -> delta c_i)."""
        self.control = scaffold_server_control(self.control, extras, self.silos, self.robustness)

    def state(self) -> dict[str, np.ndarray]:
        """What a server checkpoint keeps of it (c)."""
        return dict(self.control)

    def load_state(self, arrays: State) -> None:
        if set(arrays) != set(self.control):
            raise ValueError("checkpoint: SCAFFOLD's server control variate does not match this run's model")
        self.control = {name: np.array(arrays[name], dtype=np.float32, copy=True) for name in self.control}


class DriftCorrected(Plain):
    """Local steps on g + correction (correction frozen over the round), and the round's local
    gradient estimate: the mean raw gradient of the K steps. With ``[train] optimizer = "sgd"``
    and no momentum it is the paper's (x - y) / (K lr) - correction, which equals that mean for
    plain SGD; with Adam, or SGD with momentum, the weights moved by other steps than the
    gradients', so the mean of the raw gradients is taken directly (what (x - y) / (K lr) -
    correction would be under plain SGD)."""

    def __init__(self, learner):
        super().__init__(learner)
        self.names = [name for name, _ in learner.backbone.named_parameters()]
        self.zero = [torch.zeros_like(p, memory_format=torch.contiguous_format) for p in learner.backbone.parameters()]
        self.correction = [z.clone() for z in self.zero]
        self.start: list[torch.Tensor] = []
        self.gradient_sum = [z.clone() for z in self.zero]
        self.steps = 0  # local steps of this round so far (K)

    def begin_round(self, learner, round_k):
        self.correction = self.round_correction()
        self.start = [p.detach().clone() for p in learner.backbone.parameters()]
        self.gradient_sum = [z.clone() for z in self.zero]
        self.steps = 0

    def round_correction(self) -> list:
        raise NotImplementedError

    def correct_gradients(self, learner):
        self.steps += 1
        with torch.no_grad():
            for p, correction, total in zip(learner.backbone.parameters(), self.correction, self.gradient_sum,
                                            strict=True):
                if p.grad is None:
                    p.grad = torch.zeros_like(p)
                total.add_(p.grad)
                p.grad.add_(correction)

    @property
    def plain_sgd(self) -> bool:
        """Plain SGD: the weights moved by exactly lr x the corrected gradients."""
        return self.train_cfg.optimizer == "sgd" and not self.train_cfg.momentum

    def local_gradient_estimate(self, learner, steps: int) -> list:
        if self.plain_sgd:
            return [local_gradient_estimate(x, p.detach(), c, steps, self.train_cfg.lr)
                    for x, p, c in zip(self.start, learner.backbone.parameters(), self.correction, strict=True)]
        return [total / steps for total in self.gradient_sum]

    def _named(self, prefix: str, tensors: list[torch.Tensor]) -> dict[str, np.ndarray]:
        return {f"{prefix}/{name}": np.array(t.detach().cpu().numpy(), dtype=np.float32, order="C", copy=True)
                for name, t in zip(self.names, tensors, strict=True)}

    def _tensors(self, prefix: str, arrays: Mapping[str, Any]) -> list:
        return [torch.as_tensor(np.array(arrays[f"{prefix}/{name}"], dtype=np.float32, copy=True)).reshape(z.shape)
                for name, z in zip(self.names, self.zero, strict=True)]


def saved_state(tensors: Mapping[str, Any], name: str, algo: str) -> Any:
    try:
        return tensors[name]
    except KeyError:
        raise ValueError(f"checkpoint lacks the {algo} objective's state {name!r}") from None
