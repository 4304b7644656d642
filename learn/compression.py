"""STAR: sparse ternary compression (STC) in server-based FL, up- and downstream, with error feedback.

Sattler, Wiedemann, Mueller, Samek, "Robust and communication-efficient federated learning
from non-IID data" (IEEE TNNLS 2019), Algorithm 2, on top of :class:`proto.codecs.StcEncoder`
(Algorithm 1). What travels in SFL round k with ``train.codec = "stc"``:

- downstream (server -> silos, ``global`` message, codec ``stc``): the compressed averaged
  delta D_k with global_k = global_{k-1} + D_k (D_0 = 0: every silo starts from the same
  seed-initialised model, so the full model is never sent), plus ``meta["global_hash"]`` so a
  silo can check it holds exactly the server's global_k;
- upstream (silo -> server, ``weights`` message, codec ``stc``): C_i(trained_i - global_k), the
  silo's STC-compressed weight delta, the residual kept in the silo (error feedback);
- the server averages the decoded deltas (FedAvg weights by sample count), compresses the
  average with its own encoder (downstream residual) and sets global_{k+1} = global_k + D_{k+1};
  silos apply the very same D_{k+1} to their copy of global_k, so both sides hold bit-identical
  weights (float32 addition of identical arrays).

BN running statistics (running_mean / running_var) are *not* compressed: they are not
gradients (error feedback on a moving average makes little sense), they are ~0.3 % of DroNet's
floats, and ternarised they would leave the global model evaluating with badly wrong
normalisation. They travel raw, as full values, FedAvg-averaged like plain SFL. Because an
``stc`` frame codes every float tensor as sparse ternary (:mod:`proto.wire`), these raw float32
buffers ride in the same frame as their IEEE-754 bit patterns in a ``uint32`` tensor of the same
name and shape (a lossless view, checked for finiteness on arrival).

Nothing here knows of buses or processes: :class:`StarSilo` and :class:`StarServer` map
states to wire tensors and back.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
from torch import nn

from fedcdl.proto.codecs import StcEncoder
from fedcdl.learn.aggregate import Robustness, fedavg, robust_fedavg, state_hash

State = Mapping[str, np.ndarray]
BITS_DTYPE = "uint32"  # float32 buffers travel as their bit patterns in an stc frame


def parameter_names(module: nn.Module) -> set[str]:
    """Names of the trainable parameters (compressed); every other exchanged float is a buffer."""
    return {name for name, _ in module.named_parameters()}


def stc_wire_specs(module: nn.Module) -> dict[str, tuple[str, tuple[int, ...]]]:
    """Expected (dtype, shape) of each tensor of an STAR message, for strict decoding."""
    from fedcdl.learn.learner import tensor_specs

    params = parameter_names(module)
    return {name: (dtype if name in params else BITS_DTYPE, shape)
            for name, (dtype, shape) in tensor_specs(module).items()}


def _to_wire(deltas: State, buffers: State) -> dict[str, np.ndarray]:
    tensors = {name: np.asarray(value, dtype=np.float32) for name, value in deltas.items()}
    for name, value in buffers.items():
        tensors[name] = np.ascontiguousarray(value, dtype=np.float32).view(np.uint32)
    return tensors


def _from_wire(tensors: State, params: set[str]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    deltas, buffers = {}, {}
    for name, value in tensors.items():
        if name in params:
            deltas[name] = np.asarray(value, dtype=np.float32)
        else:
            raw = np.ascontiguousarray(value).view(np.float32)
            if not np.isfinite(raw).all():
                raise ValueError(f"STAR message: non-finite BN buffer {name!r}")
            buffers[name] = raw
    return deltas, buffers


def apply_delta(state: State, deltas: State, buffers: State) -> dict[str, np.ndarray]:
    """global_{k+1} = global_k + D (parameters, float32) with the buffers replaced by the raw ones."""
    out = {}
    for name, value in state.items():
        if name in deltas:
            out[name] = np.add(value, deltas[name], dtype=np.float32)
        else:
            out[name] = np.array(buffers[name], dtype=np.float32, copy=True)
    return out


class StarSilo:
    """A silo's side: its copy of the global model and its upstream encoder (residual)."""

    def __init__(self, initial_state: State, params: set[str], sparsity: float) -> None:
        self.params = set(params)
        self.global_state = {name: np.array(value, dtype=np.float32, copy=True) for name, value in initial_state.items()}
        self.encoder = StcEncoder(sparsity)

    def receive_global(self, tensors: State, meta: Mapping | None = None) -> dict[str, np.ndarray]:
        """Apply the server's compressed delta D_k; returns global_k (checked against the server's hash)."""
        deltas, buffers = _from_wire(tensors, self.params)
        self.global_state = apply_delta(self.global_state, deltas, buffers)
        expected = (meta or {}).get("global_hash")
        if expected and state_hash(self.global_state) != expected:
            raise ValueError("STAR: this silo's copy of the global model differs from the server's "
                             "(a downstream delta was lost or applied twice)")
        return self.global_state

    def encode_update(self, trained: State) -> dict[str, np.ndarray]:
        """Wire tensors of C(trained - global_k) plus the trained BN buffers (raw)."""
        deltas = {name: np.subtract(trained[name], self.global_state[name], dtype=np.float32)
                  for name in trained if name in self.params}
        buffers = {name: trained[name] for name in trained if name not in self.params}
        return _to_wire(self.encoder.compress(deltas), buffers)

    def residual_norm(self) -> float:
        return float(np.sqrt(sum(float(np.sum(r * r)) for r in self.encoder.residual.values())))


class StarServer:
    """The server's side: the downstream encoder and the delta D_k the next broadcast carries."""

    def __init__(self, initial_state: State, params: set[str], sparsity: float,
                 robustness: Robustness = Robustness()) -> None:
        self.params = set(params)
        self.encoder = StcEncoder(sparsity)
        self.pending = {name: np.zeros_like(value, dtype=np.float32)
                        for name, value in initial_state.items() if name in self.params}

    def broadcast_tensors(self, global_state: State) -> tuple[dict[str, np.ndarray], dict[str, str]]:
        """Wire tensors (D_k + raw buffers of global_k) and meta (the hash of global_k)."""
        buffers = {name: value for name, value in global_state.items() if name not in self.params}
        return _to_wire(self.pending, buffers), {"global_hash": state_hash(global_state)}

    def aggregate(self, global_state: State, updates: Mapping[int, State],
                  samples: Mapping[int, int]) -> dict[str, np.ndarray]:
        """global_{k+1} = global_k + C(FedAvg of the decoded deltas); buffers FedAvg-averaged raw."""
        decoded = {j: _from_wire(tensors, self.params) for j, tensors in updates.items()}
        mean_delta = fedavg({j: d for j, (d, _) in decoded.items()}, samples)
        mean_buffers = fedavg({j: b for j, (_, b) in decoded.items()}, samples)
        self.pending = self.encoder.compress(mean_delta)
        return apply_delta(global_state, self.pending, mean_buffers)

    def residual_norm(self) -> float:
        return float(np.sqrt(sum(float(np.sum(r * r)) for r in self.encoder.residual.values())))


class RawSilo:
    """Plain SFL (FedAvg): the trained backbone goes up whole, the global model comes down whole."""

    def __init__(self, initial_state: State, params: set[str], sparsity: float) -> None:
        del initial_state, params, sparsity

    def receive_global(self, tensors: State, meta: Mapping | None = None) -> State:
        return tensors

    def encode_update(self, trained: State) -> State:
        return trained


class RawServer:
    """Plain SFL: global_{k+1} = FedAvg of the silos' trained backbones (or the run's robust
    aggregator around global_k)."""

    def __init__(self, initial_state: State, params: set[str], sparsity: float,
                 robustness: Robustness = Robustness()) -> None:
        del initial_state, params, sparsity
        self.robustness = robustness

    def broadcast_tensors(self, global_state: State) -> tuple[State, dict[str, str]]:
        return global_state, {}

    def aggregate(self, global_state: State, updates: Mapping[int, State],
                  samples: Mapping[int, int]) -> dict[str, np.ndarray]:
        return robust_fedavg(updates, samples, global_state, self.robustness)


@dataclass(frozen=True)
class UpdateCodec:
    """What SFL sends each way, picked by ``[train] codec``: the silo's and the server's halves
    and the wire specs both check their frames against."""

    name: str
    silo: type
    server: type
    wire_specs: Callable[[nn.Module], dict[str, tuple[str, tuple[int, ...]]]]


def _raw_specs(module: nn.Module) -> dict[str, tuple[str, tuple[int, ...]]]:
    from fedcdl.learn.learner import tensor_specs

    return tensor_specs(module)


UPDATE_CODECS: dict[str, UpdateCodec] = {
    "raw": UpdateCodec("raw", RawSilo, RawServer, _raw_specs),
    "stc": UpdateCodec("stc", StarSilo, StarServer, stc_wire_specs),  # STAR
}


def update_codec(name: str) -> UpdateCodec:
    try:
        return UPDATE_CODECS[name]
    except KeyError:
        raise ValueError(f"[train] codec: {name!r} is not one of {sorted(UPDATE_CODECS)}") from None
