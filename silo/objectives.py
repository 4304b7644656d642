"""Local objectives: what one silo minimises in its u local steps, picked by ``[run] algo``.

An objective is a small strategy with no knowledge of processes or transports: it is told
when a round begins and does one optimisation step on a batch. A new method plugs in here
with one class and one :data:`OBJECTIVES` entry; the run settings accept any registered name.

- ``plain``: L_lr (MSE or MAE) on the backbone.
- ``fedprox``: L_lr + mu/2 ||w - w_t||^2, w_t the weights the round starts from (Li et al.,
  MLSys 2020, Eq. 2).
- ``cdl``: the Contrastive Divergence Loss of Do et al. on a Siamese pair (see silo/cdl.py).
- ``scaffold`` (SFL) and ``tracking`` (DFL): local steps on a drift-corrected gradient, with
  extra state (control variates, a gradient tracker) exchanged beside the backbone (silo/drift.py).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar, Protocol

import numpy as np
import torch
from torch import nn

from silo import drift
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

    # -- extra exchanged state (SCAFFOLD's control variates, gradient tracking's tracker) ----------
    # An objective with ``extra_state`` sends one tensor per trainable parameter beside the backbone,
    # named ``<extra_state>/<parameter>``, in the same signed message; the roles put them in and take
    # them out (silo/exchange.py), the wire only sees more tensors of declared names and shapes.
    extra_state: ClassVar[str] = ""          # name prefix of the extra tensors; "": none
    modes: ClassVar[tuple[str, ...]] = ("cll", "sfl", "dfl")  # the run modes the objective makes sense in
    server_rule: ClassVar[type | None] = None  # SFL: the server's half of the extra state (silo/drift.py)

    @classmethod
    def extra_specs(cls, module: nn.Module) -> dict[str, tuple[str, tuple[int, ...]]]:
        """name -> (dtype, shape) of the extra tensors in every weights (and SFL global) message."""
        if not cls.extra_state:
            return {}
        return {f"{cls.extra_state}/{name}": ("float32", tuple(p.shape)) for name, p in module.named_parameters()}

    def local_steps_done(self, learner: LocalLearner, round_k: int, steps: int) -> None:
        """Called after a round's u local steps (SCAFFOLD: c_i+; tracking: the pre-mix tracker)."""

    def outgoing(self) -> dict[str, np.ndarray]:
        """The extra tensors of this round's weights message ({} without extra state)."""
        return {}

    def incoming(self, tensors: Mapping[str, np.ndarray]) -> None:
        """The extra tensors that came in: SFL, the global message's; DFL, the mixed ones."""

    def state_tensors(self) -> dict[str, torch.Tensor]:
        """What a silo checkpoint keeps of the objective's own state."""
        return {}

    def load_state_tensors(self, tensors: Mapping[str, torch.Tensor]) -> None:
        """Inverse of :meth:`state_tensors`."""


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
        self.correct_gradients(learner)
        learner.backbone_opt.step()
        return {"loss": float(loss.detach()), "regression": regression}

    def correct_gradients(self, learner: LocalLearner) -> None:
        """Change the backbone's gradients before the optimiser step (SCAFFOLD, tracking); by default none."""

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


# -- methods against client drift that exchange extra state (issue 15; arithmetic in silo/drift.py) --

class _DriftCorrected(Plain):
    """Local steps on g + correction (correction frozen over the round), and the round's local
    gradient estimate: the mean raw gradient of the K steps. With ``[train] optimizer = "sgd"``
    it is the paper's (x - y) / (K lr) - correction, which equals that mean for plain SGD; with
    Adam the weights moved by Adam's normalised steps, so the mean of the raw gradients is taken
    directly (what (x - y) / (K lr) - correction would be under SGD)."""

    def __init__(self, learner):
        super().__init__(learner)
        self.names = [name for name, _ in learner.backbone.named_parameters()]
        self.zero = [torch.zeros_like(p, memory_format=torch.contiguous_format) for p in learner.backbone.parameters()]
        self.correction = [z.clone() for z in self.zero]
        self.start: list[torch.Tensor] = []
        self.gradient_sum = [z.clone() for z in self.zero]

    def begin_round(self, learner, round_k):
        self.correction = self.round_correction()
        self.start = [p.detach().clone() for p in learner.backbone.parameters()]
        self.gradient_sum = [z.clone() for z in self.zero]

    def round_correction(self) -> list[torch.Tensor]:
        raise NotImplementedError

    def correct_gradients(self, learner):
        with torch.no_grad():
            for p, correction, total in zip(learner.backbone.parameters(), self.correction, self.gradient_sum,
                                            strict=True):
                if p.grad is None:
                    p.grad = torch.zeros_like(p)
                total.add_(p.grad)
                p.grad.add_(correction)

    def local_gradient_estimate(self, learner, steps: int) -> list[torch.Tensor]:
        if self.train_cfg.optimizer == "sgd":
            return [drift.local_gradient_estimate(x, p.detach(), c, steps, self.train_cfg.lr)
                    for x, p, c in zip(self.start, learner.backbone.parameters(), self.correction, strict=True)]
        return [total / steps for total in self.gradient_sum]

    def _named(self, prefix: str, tensors: list[torch.Tensor]) -> dict[str, np.ndarray]:
        return {f"{prefix}/{name}": np.array(t.detach().cpu().numpy(), dtype=np.float32, order="C", copy=True)
                for name, t in zip(self.names, tensors, strict=True)}

    def _tensors(self, prefix: str, arrays: Mapping[str, Any]) -> list[torch.Tensor]:
        return [torch.as_tensor(np.array(arrays[f"{prefix}/{name}"], dtype=np.float32, copy=True)).reshape(z.shape)
                for name, z in zip(self.names, self.zero, strict=True)]


class Scaffold(_DriftCorrected):
    """SCAFFOLD (Karimireddy et al., ICML 2020, Algorithm 1): local steps on g - c_i + c; after them
    c_i+ = c_i - c + (x - y_i) / (K lr) (option II); the update carries delta c_i = c_i+ - c_i."""

    name = "scaffold"
    modes = ("sfl",)
    extra_state = drift.CONTROL
    server_rule = drift.ScaffoldServer

    def __init__(self, learner):
        super().__init__(learner)
        self.client_control = [z.clone() for z in self.zero]   # c_i
        self.server_control = [z.clone() for z in self.zero]   # c, from the last global message
        self.delta = [z.clone() for z in self.zero]

    def incoming(self, tensors):
        self.server_control = self._tensors(self.extra_state, tensors)

    def round_correction(self):
        return [c - ci for c, ci in zip(self.server_control, self.client_control, strict=True)]

    def local_steps_done(self, learner, round_k, steps):
        if self.train_cfg.optimizer == "sgd":  # the paper's option II, literally
            new = [drift.scaffold_client_control(ci, c, x, p.detach(), steps, self.train_cfg.lr)
                   for ci, c, x, p in zip(self.client_control, self.server_control, self.start,
                                          learner.backbone.parameters(), strict=True)]
        else:
            new = self.local_gradient_estimate(learner, steps)
        self.delta = [n - ci for n, ci in zip(new, self.client_control, strict=True)]
        self.client_control = new

    def outgoing(self):
        return self._named(self.extra_state, self.delta)

    def state_tensors(self):
        return {f"client_control/{name}": t for name, t in zip(self.names, self.client_control, strict=True)}

    def load_state_tensors(self, tensors):
        self.client_control = [tensors[f"client_control/{name}"].clone().reshape(z.shape)
                               for name, z in zip(self.names, self.zero, strict=True)]


class GradientTracking(_DriftCorrected):
    """Gradient tracking (DSGT, Pu and Nedic 2021, adapt-then-combine, u local steps as in K-GT):
    local steps on g + (y_i - g_i^old); after them g_i^new = the round's mean local gradient, the
    message carries y_i + g_i^new - g_i^old, and the role hands back its mix by row i of A(k)."""

    name = "tracking"
    modes = ("dfl",)
    extra_state = drift.TRACKER

    def __init__(self, learner):
        super().__init__(learner)
        self.tracker = [z.clone() for z in self.zero]         # y_i (after mixing)
        self.old_gradient = [z.clone() for z in self.zero]    # g_i^old: the last round's estimate
        self.sent = [z.clone() for z in self.zero]            # y_i + g_i^new - g_i^old

    def round_correction(self):
        return [y - g for y, g in zip(self.tracker, self.old_gradient, strict=True)]

    def local_steps_done(self, learner, round_k, steps):
        new = self.local_gradient_estimate(learner, steps)
        self.sent = [drift.tracker_before_mixing(y, gn, go)
                     for y, gn, go in zip(self.tracker, new, self.old_gradient, strict=True)]
        self.old_gradient = new

    def outgoing(self):
        return self._named(self.extra_state, self.sent)

    def incoming(self, tensors):
        self.tracker = self._tensors(self.extra_state, tensors)

    def state_tensors(self):
        out = {f"tracker/{name}": t for name, t in zip(self.names, self.tracker, strict=True)}
        out.update({f"old_gradient/{name}": t for name, t in zip(self.names, self.old_gradient, strict=True)})
        return out

    def load_state_tensors(self, tensors):
        self.tracker = [tensors[f"tracker/{name}"].clone().reshape(z.shape) for name, z in zip(self.names, self.zero)]
        self.old_gradient = [tensors[f"old_gradient/{name}"].clone().reshape(z.shape)
                             for name, z in zip(self.names, self.zero)]


OBJECTIVES.update({cls.name: cls for cls in (Scaffold, GradientTracking)})


def objective_class(name: str) -> type[Objective]:
    try:
        return OBJECTIVES[name]
    except KeyError:
        raise ValueError(f"[run] algo: {name!r} is not one of {sorted(OBJECTIVES)}") from None
