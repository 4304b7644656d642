"""Local objectives: what one silo minimises in its u local steps, picked by ``[run] algo``.

An objective is a small strategy with no knowledge of processes or transports: it is told
when a round begins and does one optimisation step on a batch. A new method plugs in here
with one class and one :data:`OBJECTIVES` entry; the run settings accept any registered name.

- ``plain``: L_lr (MSE or MAE) on the backbone.
- ``fedprox``: L_lr + mu/2 ||w - w_t||^2, w_t the weights the round starts from (Li et al.,
  MLSys 2020, Eq. 2).
- ``cdl``: the Contrastive Divergence Loss of Do et al. on a Siamese pair (see silo/cdl.py).
"""

from __future__ import annotations

from typing import Any, ClassVar, Protocol

import torch
from torch import nn

from silo.cdl import BetaSchedule, cdl_losses, regression_loss


class LocalLearner(Protocol):
    """What an objective sees of silo.learner.LocalLearner: the networks and their optimisers."""

    config: Any
    train_cfg: Any
    backbone: nn.Module
    sub_network: nn.Module | None
    backbone_opt: torch.optim.Optimizer
    sub_opt: torch.optim.Optimizer | None


class Objective:
    """One local objective. ``siamese``: the learner also holds a sub-network."""

    name: ClassVar[str] = ""
    siamese: ClassVar[bool] = False

    def __init__(self, learner: LocalLearner) -> None:
        self.train_cfg = learner.train_cfg

    def begin_round(self, learner: LocalLearner, round_k: int) -> None:
        """Called before a round's local steps, on the weights the round starts from."""

    def step(self, learner: LocalLearner, images: torch.Tensor, labels: torch.Tensor,
             round_k: int) -> dict[str, float]:
        """One optimisation step; returns the losses to record (at least ``loss``)."""
        raise NotImplementedError


class Plain(Objective):
    name = "plain"

    def step(self, learner, images, labels, round_k):
        learner.backbone_opt.zero_grad(set_to_none=True)
        loss = regression_loss(learner.forward(learner.backbone, images), labels, self.train_cfg.regression_loss)
        regression = float(loss.detach())
        extra = self.extra_loss(learner)
        if extra is not None:
            loss = loss + extra
        loss.backward()
        learner.backbone_opt.step()
        return {"loss": float(loss.detach()), "regression": regression}

    def extra_loss(self, learner: LocalLearner) -> torch.Tensor | None:
        """A term added to L_lr (FedProx's proximal term); None: nothing."""
        return None


class FedProx(Plain):
    name = "fedprox"

    def __init__(self, learner):
        super().__init__(learner)
        self.anchor: list[torch.Tensor] | None = None

    def begin_round(self, learner, round_k):
        self.anchor = [p.detach().clone() for p in learner.backbone.parameters()]

    def extra_loss(self, learner):
        if self.anchor is None or self.train_cfg.fedprox_mu <= 0:
            return None
        return proximal_term(learner.backbone, self.anchor, self.train_cfg.fedprox_mu)


class Cdl(Objective):
    """L_b updates the backbone, L_s the sub-network (Eq. 3-5, 10-11); off in round 0."""

    name = "cdl"
    siamese = True

    def __init__(self, learner):
        super().__init__(learner)
        cfg = self.train_cfg
        self.beta = BetaSchedule(cfg.beta, cfg.beta_schedule, cfg.beta_final, learner.config.rounds, cfg.beta_rate)

    def step(self, learner, images, labels, round_k):
        assert learner.sub_network is not None and learner.sub_opt is not None
        learner.backbone_opt.zero_grad(set_to_none=True)
        out_b = learner.forward(learner.backbone, images)
        cdl_on = round_k > 0
        learner.sub_opt.zero_grad(set_to_none=True)
        # Round 0: CDL is off and the sub-network stays an exact copy (no forward, no BN update).
        out_s = learner.forward(learner.sub_network, images) if cdl_on else out_b
        terms = cdl_losses(out_b, out_s, labels, self.beta.at(round_k), cdl_on=cdl_on,
                           regression=self.train_cfg.regression_loss)
        terms.total.backward()
        learner.backbone_opt.step()
        if cdl_on:
            learner.sub_opt.step()
        return {"loss": float(terms.backbone_loss.detach()), "regression": float(terms.regression.detach()),
                "divergence": float(terms.divergence), "sub_loss": float(terms.sub_network_loss.detach())}


def proximal_term(module: nn.Module, anchor: list[torch.Tensor], mu: float) -> torch.Tensor:
    """FedProx (Li et al., MLSys 2020, Eq. 2): mu/2 * ||w - w_t||^2 over the parameters."""
    terms = [torch.sum((p - a) ** 2) for p, a in zip(module.parameters(), anchor, strict=True)]
    return 0.5 * mu * torch.stack(terms).sum()


OBJECTIVES: dict[str, type[Objective]] = {cls.name: cls for cls in (Plain, FedProx, Cdl)}


def objective_class(name: str) -> type[Objective]:
    try:
        return OBJECTIVES[name]
    except KeyError:
        raise ValueError(f"[run] algo: {name!r} is not one of {sorted(OBJECTIVES)}") from None
