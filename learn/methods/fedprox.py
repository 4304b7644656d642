"""``fedprox``: L_lr + mu/2 ||w - w_t||^2, w_t the weights the round starts from (Li et al.,
MLSys 2020, Eq. 2)."""

from __future__ import annotations

from dataclasses import dataclass

from fedcdl.learn.method import Method, MethodSettings, option, torch
from fedcdl.learn.methods.plain import Plain


@dataclass(frozen=True)
class FedProxSettings(MethodSettings):
    mu: float = option(0.01, "weight mu of the proximal term", low=0.0, high=1e6, flag="mu")


class FedProx(Plain):
    name = "fedprox"

    def __init__(self, learner):
        super().__init__(learner)
        self.anchor = None

    def begin_round(self, learner, round_k):
        self.anchor = [p.detach().clone() for p in learner.backbone.parameters()]

    def extra_loss(self, learner):
        if self.anchor is None or self.settings.mu <= 0:
            return None
        return proximal_term(learner.backbone, self.anchor, self.settings.mu)


def proximal_term(module, anchor, mu: float):
    """FedProx (Li et al., MLSys 2020, Eq. 2): mu/2 * ||w - w_t||^2 over the parameters."""
    terms = [torch.sum((p - a) ** 2) for p, a in zip(module.parameters(), anchor, strict=True)]
    return 0.5 * mu * torch.stack(terms).sum()


METHOD = Method("fedprox", FedProx, settings=FedProxSettings, reference="Li et al., MLSys 2020",
                summary="L_lr + mu/2 \\|w - w_t\\|^2: a proximal pull to the weights the round starts from")
