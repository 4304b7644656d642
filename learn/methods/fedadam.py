"""``fedadam`` (SFL): plain local steps; the server takes an Adam-like step on the silos' mean
change (Reddi et al., "Adaptive Federated Optimization", ICLR 2021, Algorithm 2, FedAdam).

With delta_t = aggregate - x_t: m_t = b1 m + (1 - b1) delta_t, v_t = b2 v + (1 - b2) delta_t^2,
x_{t+1} = x_t + eta m_t / (sqrt(v_t) + tau); no bias correction, as in the paper.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fedcdl.learn.method import Method, MethodSettings, option
from fedcdl.learn.methods.plain import Plain
from fedcdl.learn.server_step import ServerStep


@dataclass(frozen=True)
class FedAdamSettings(MethodSettings):
    server_lr: float = option(0.01, "server learning rate eta", low=0.0, high=1e3, low_open=True,
                              flag="fedadam-server-lr")
    beta1: float = option(0.9, "first-moment decay b1", low=0.0, high=1.0)
    beta2: float = option(0.99, "second-moment decay b2", low=0.0, high=1.0)
    tau: float = option(1e-3, "adaptivity tau (the paper's best across tasks)", low=0.0, high=1.0, low_open=True)


class FedAdam(ServerStep):
    def __init__(self, settings: FedAdamSettings, params: set[str]) -> None:
        super().__init__(params)
        self.settings = settings

    def update(self, weights, delta):
        s = self.settings
        m, v = self.slot("m", delta), self.slot("v", delta)
        b1, b2 = np.float32(s.beta1), np.float32(s.beta2)
        eta, tau = np.float32(s.server_lr), np.float32(s.tau)
        out = {}
        for name, change in delta.items():
            m[name] = b1 * m[name] + (np.float32(1) - b1) * change
            v[name] = b2 * v[name] + (np.float32(1) - b2) * change * change
            out[name] = weights[name] + eta * m[name] / (np.sqrt(v[name]) + tau)
        return out


class FedAdamLocal(Plain):
    name = "fedadam"


METHOD = Method("fedadam", FedAdamLocal, modes=("sfl",), settings=FedAdamSettings, server_step=FedAdam,
                reference="Reddi et al., ICLR 2021",
                summary="plain local steps; the server takes an Adam step (no bias correction) on the silos' "
                        "mean change")
