"""The SFL server's step after aggregation: where a server optimizer plugs in.

FedAvg takes the aggregate as the next global model. A server optimizer treats the change
the silos propose, delta = aggregate - global (Reddi et al., "Adaptive Federated
Optimization", ICLR 2021: the negative pseudo-gradient), as a gradient step of its own:
FedAvgM adds server momentum (Hsu et al., 2019), FedAdam an Adam-like adaptive step (Reddi
et al., Algorithm 2). A method declares its step (``Method(server_step=...)``: a factory of
its settings); the server calls :meth:`ServerStep.step` on the trainable parameters after
every aggregation and keeps the optimizer's state in its checkpoint. Buffers (BatchNorm's
running statistics) take the aggregate as they are: they are not gradients.

Arithmetic in float32 numpy, the same on every bus and process.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np


State = Mapping[str, np.ndarray]


class ServerStep:
    """A server optimizer: global model and aggregate in, next global model out; state in
    :meth:`state` (named arrays, saved beside the global model) between rounds."""

    prefix = "server_step"  # the checkpoint names of its state: server_step/<slot>/<parameter>

    def __init__(self, params: set[str]) -> None:
        self.params = set(params)
        self.slots: dict[str, dict[str, np.ndarray]] = {}

    def step(self, global_state: State, aggregate: State) -> dict[str, np.ndarray]:
        """The next global model; parameters through :meth:`update`, buffers as aggregated."""
        delta = {name: np.subtract(aggregate[name], global_state[name], dtype=np.float32)
                 for name in sorted(self.params)}
        moved = self.update({name: np.asarray(global_state[name], dtype=np.float32) for name in delta}, delta)
        return {name: (moved[name] if name in self.params else np.asarray(value)) for name, value in aggregate.items()}

    def update(self, weights: dict[str, np.ndarray], delta: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The parameters after one server step on the silos' proposed change ``delta``."""
        raise NotImplementedError

    def slot(self, name: str, like: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """An optimizer state slot (momentum, second moment), zeros the first time."""
        if name not in self.slots:
            self.slots[name] = {key: np.zeros_like(value, dtype=np.float32) for key, value in like.items()}
        return self.slots[name]

    def state(self) -> dict[str, np.ndarray]:
        return {f"{self.prefix}/{slot}/{name}": value for slot, values in self.slots.items()
                for name, value in values.items()}

    def load_state(self, arrays: Mapping[str, Any]) -> None:
        self.slots = {}
        for key, value in arrays.items():
            _, slot, name = key.split("/", 2)
            self.slots.setdefault(slot, {})[name] = np.array(value, dtype=np.float32, copy=True)


def server_step_for(config: Any, params: set[str]) -> ServerStep | None:
    """The run's server step (None: FedAvg's, the aggregate as it is)."""
    from fedcdl.learn.method import method, settings_of

    factory = method(config.algo).server_step
    return None if factory is None else factory(settings_of(config), params)

