"""``fedavgm`` (SFL): plain local steps; the server moves the global model with momentum on
the silos' mean change (Hsu, Qi, Brown, "Measuring the effects of non-identical data
distribution for federated visual classification", 2019). Server momentum 0 and server
learning rate 1 give FedAvg."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fedcdl.learn.method import Method, MethodSettings, option
from fedcdl.learn.methods.plain import Plain
from fedcdl.learn.server_step import ServerStep


@dataclass(frozen=True)
class FedAvgMSettings(MethodSettings):
    server_lr: float = option(1.0, "server learning rate", low=0.0, high=1e3, low_open=True)
    momentum: float = option(0.9, "server momentum beta", low=0.0, high=1.0)


class FedAvgM(ServerStep):
    """v <- beta v + delta; w <- w + lr v, delta the aggregate minus the global model."""

    def __init__(self, settings: FedAvgMSettings, params: set[str]) -> None:
        super().__init__(params)
        self.settings = settings

    def update(self, weights, delta):
        velocity = self.slot("velocity", delta)
        beta, lr = np.float32(self.settings.momentum), np.float32(self.settings.server_lr)
        for name, change in delta.items():
            velocity[name] = beta * velocity[name] + change
        return {name: weights[name] + lr * velocity[name] for name in delta}


class FedAvgMLocal(Plain):
    name = "fedavgm"


METHOD = Method("fedavgm", FedAvgMLocal, modes=("sfl",), settings=FedAvgMSettings, server_step=FedAvgM,
                reference="Hsu, Qi, Brown 2019",
                summary="plain local steps; the server steps the global model with momentum on the silos' mean change")
