"""Methods against client drift that exchange extra state: SCAFFOLD (SFL) and gradient tracking (DFL).

The arithmetic only, on named float32 numpy arrays or torch tensors; no transport, no roles.
The local objectives that use it are :class:`learn.objectives.Scaffold` and
:class:`learn.objectives.GradientTracking`; docs/METHODS.md writes out the equations.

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

import numpy as np

from fedcdl.learn.aggregate import Robustness, clipped, coordinatewise, weighted_sum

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

