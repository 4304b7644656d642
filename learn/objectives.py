"""Local objectives: what one silo minimises in its u local steps, picked by ``[run] algo``.

An objective is a small strategy with no knowledge of processes or transports: it is told
when a round begins and does one optimisation step on a batch. A new method plugs in here
with one class and one :data:`OBJECTIVES` entry; the run settings accept any registered name.

- ``plain``: L_lr (MSE or MAE) on the backbone.
- ``fedprox``: L_lr + mu/2 ||w - w_t||^2, w_t the weights the round starts from (Li et al.,
  MLSys 2020, Eq. 2).
- ``cdl``: the Contrastive Divergence Loss of Do et al. on a Siamese pair (see learn/cdl.py),
  in any of its readings (``[train] cdl_*``, docs/METHODS.md).
- ``moon``: L_lr + mu * l_con, MOON's model-contrastive loss (Li, He, Song, CVPR 2021, Eq. 3).
- ``scaffold`` (SFL) and ``tracking`` (DFL): local steps on a drift-corrected gradient, with
  extra state (control variates, a gradient tracker) exchanged beside the backbone (learn/drift.py).

Objectives see the learner's networks at three moments: ``begin_round`` (the weights the
round starts from: SFL's global model, DFL's mixed one), ``step`` and ``end_round`` (after
the local steps, before the silo publishes and mixes: the pre-mix model). That is all they
need of the round protocol; they never see a message or a transport (extra exchanged state
is declared, and carried by the roles: learn/exchange.py).
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Iterator, Mapping
from typing import Any, ClassVar, Protocol

import numpy as np
import torch
from torch import nn


from fedcdl.learn import drift, optim
from fedcdl.learn.cdl import (BetaSchedule, PairViews, cdl_losses, cdl_terms, random_projection, regression_loss,
                      residual_variance)


class LocalLearner(Protocol):
    """What an objective sees of learn.learner.LocalLearner: the networks and their optimisers."""

    config: Any
    train_cfg: Any
    backbone: nn.Module
    sub_network: nn.Module | None
    backbone_opt: optim.Optimizer
    sub_opt: optim.Optimizer | None

    def forward(self, module: nn.Module, images: torch.Tensor) -> torch.Tensor: ...

    def forward_with_representation(self, module: nn.Module,
                                    images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]: ...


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

    def end_round(self, learner: LocalLearner, round_k: int) -> None:
        """Called after a round's local steps, on the pre-mix weights (before publishing)."""

    @classmethod
    def trains_sub_network(cls, train_cfg: Any) -> bool:
        """Whether the sub-network (if any) has an optimiser of its own."""
        return cls.siamese

    def checkpoint_state(self, learner: LocalLearner) -> tuple[dict[str, torch.Tensor], dict]:
        """State beyond the learner's (tensors, JSON meta) needed to continue bit-identically."""
        return {}, {}

    def restore_state(self, learner: LocalLearner, tensors: Mapping[str, torch.Tensor], meta: Mapping) -> None:
        """Inverse of :meth:`checkpoint_state`."""

    # -- extra exchanged state (SCAFFOLD's control variates, gradient tracking's tracker) ----------
    # An objective with ``extra_state`` sends one tensor per trainable parameter beside the backbone,
    # named ``<extra_state>/<parameter>``, in the same signed message; the roles put them in and take
    # them out (learn/exchange.py), the wire only sees more tensors of declared names and shapes.
    extra_state: ClassVar[str] = ""          # name prefix of the extra tensors; "": none
    server_rule: ClassVar[type | None] = None  # SFL: the server's half of the extra state (learn/drift.py)

    @classmethod
    def extra_specs(cls, module: nn.Module) -> dict[str, tuple[str, tuple[int, ...]]]:
        """name -> (dtype, shape) of the extra tensors in every weights (and SFL global) message."""
        if not cls.extra_state:
            return {}
        return {f"{cls.extra_state}/{name}": ("float32", tuple(p.shape)) for name, p in module.named_parameters()}

    def outgoing(self) -> dict[str, np.ndarray]:
        """The extra tensors of this round's weights message ({} without extra state)."""
        return {}

    def incoming(self, tensors: Mapping[str, np.ndarray]) -> None:
        """The extra tensors that came in: SFL, the global message's; DFL, the mixed ones."""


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
    """L_b updates the backbone, L_s the sub-network (Eq. 3-5, 10-11); off in round 0.

    The readings (``[train] cdl_*``): H on the steering output, the features before the
    head, or a fixed random projection of them; H Bernoulli, Gaussian or softmax KL; the
    backbone's weight beta or 1, times lambda; the sub-network distilled (L_cd- only), a
    local expert (L_lr + L_cd-) or the pre-mix snapshot of the previous round (no optimiser);
    seeded from the backbone after round 0 or left the untrained copy; targets in train or
    eval mode."""

    name = "cdl"
    siamese = True

    def __init__(self, learner):
        super().__init__(learner)
        cfg = self.train_cfg
        self.beta = BetaSchedule(cfg.beta, cfg.beta_schedule, cfg.beta_final, learner.config.rounds, cfg.beta_rate)
        self.seed = learner.config.seed
        self.projection: torch.Tensor | None = None   # cdl_on = projection: built on first use, from the seed
        self.sigma2: float | None = None               # gaussian: running sigma^2 of the backbone's residual
        self.sub_seeded = False                        # after_round0: the sub-network is the round-0 backbone

    @classmethod
    def trains_sub_network(cls, train_cfg):
        return train_cfg.cdl_sub != "snapshot"

    # -- what H reads -----------------------------------------------------------------------
    def _views(self, learner, module, images) -> tuple[torch.Tensor, torch.Tensor]:
        """(steering output, what H reads) of one forward pass of ``module``."""
        on = self.train_cfg.cdl_on
        if on == "output":
            out = learner.forward(module, images)
            return out, out
        out, z = learner.forward_with_representation(module, images)
        if on == "features":
            return out, z
        if self.projection is None:
            self.projection = random_projection(z.shape[1], self.train_cfg.cdl_projection_dim, self.seed)
        return out, z @ self.projection

    def _target(self, learner, module, images) -> torch.Tensor:
        """The other network's view as a detached target, in ``cdl_target_mode``."""
        with torch.no_grad(), mode(module, train=self.train_cfg.cdl_target_mode == "train"):
            return self._views(learner, module, images)[1]

    # -- a step ---------------------------------------------------------------------------------
    def step(self, learner, images, labels, round_k):
        cfg = self.train_cfg
        assert learner.sub_network is not None
        trains_sub = round_k > 0 and learner.sub_opt is not None
        learner.backbone_opt.zero_grad(set_to_none=True)
        if learner.sub_opt is not None:
            learner.sub_opt.zero_grad(set_to_none=True)
        out_b, h_b = self._views(learner, learner.backbone, images)
        if cfg.cdl_divergence == "gaussian":
            self.sigma2 = residual_variance(self.sigma2, out_b, labels)
        if round_k == 0:
            # Round 0: CDL is off and the sub-network is left alone (no forward, no BN update).
            terms = cdl_losses(out_b, out_b, labels, self.beta.at(round_k), cdl_on=False,
                               regression=cfg.regression_loss)
        else:
            terms = cdl_terms(self._pair(learner, images, out_b, h_b, trains_sub), labels, self.beta.at(round_k),
                              divergence_kind=cfg.cdl_divergence, weight=cfg.cdl_weight, lam=cfg.cdl_lambda,
                              expert=cfg.cdl_sub == "expert", sigma2=1.0 if self.sigma2 is None else self.sigma2,
                              temperature=cfg.cdl_temperature, regression=cfg.regression_loss)
        terms.total.backward()
        learner.backbone_opt.step()
        if trains_sub:
            learner.sub_opt.step()
        return {"loss": float(terms.backbone_loss.detach()), "regression": float(terms.regression.detach()),
                "divergence": float(terms.divergence), "sub_loss": float(terms.sub_network_loss.detach())}

    def _pair(self, learner, images, out_b, h_b, trains_sub) -> PairViews:
        sub = learner.sub_network
        eval_targets = self.train_cfg.cdl_target_mode == "eval"
        if not trains_sub:  # snapshot: the sub-network only gives the target
            return PairViews(out_b, h_b, self._target(learner, sub, images))
        out_s, h_s = self._views(learner, sub, images)
        if eval_targets:
            return PairViews(out_b, h_b, self._target(learner, sub, images), out_s, h_s,
                             self._target(learner, learner.backbone, images))
        return PairViews(out_b, h_b, h_s.detach(), out_s, h_s, h_b.detach())

    # -- the sub-network between rounds ------------------------------------------------------
    def end_round(self, learner, round_k):
        """snapshot: the sub-network becomes this round's pre-mix backbone. after_round0: once,
        after the first round's local steps, it becomes a copy of the backbone with a fresh
        optimiser (the paper: it "shares the same weights with the backbone during the first
        communication round")."""
        cfg = self.train_cfg
        if cfg.cdl_sub == "snapshot":
            copy_weights(learner.backbone, learner.sub_network)
        elif cfg.cdl_sub_init == "after_round0" and not self.sub_seeded:
            copy_weights(learner.backbone, learner.sub_network)
            if learner.sub_opt is not None:
                learner.sub_opt.state.clear()
        self.sub_seeded = True

    def checkpoint_state(self, learner):
        return {}, {"sigma2": self.sigma2, "sub_seeded": self.sub_seeded}

    def restore_state(self, learner, tensors, meta):
        self.sigma2 = meta.get("sigma2")
        self.sub_seeded = bool(meta.get("sub_seeded", True))  # an older checkpoint: never re-seed


class Moon(Objective):
    """MOON (Li, He, Song, CVPR 2021): L = L_lr + mu * l_con (Eq. 3), on the features the head
    reads. z: this model's, z_glob: the frozen model the round started from (SFL: the global
    model; DFL: the mixed one), z_prev: this silo's frozen model after its previous round's
    local steps (before mixing). Round 0 has no previous model: l_con is off."""

    name = "moon"

    def __init__(self, learner):
        super().__init__(learner)
        self.round_start: nn.Module | None = None
        self.previous: nn.Module | None = None

    def begin_round(self, learner, round_k):
        self.round_start = frozen_copy(learner.backbone)

    def end_round(self, learner, round_k):
        self.previous = frozen_copy(learner.backbone)

    def step(self, learner, images, labels, round_k):
        cfg = self.train_cfg
        learner.backbone_opt.zero_grad(set_to_none=True)
        out, z = learner.forward_with_representation(learner.backbone, images)
        loss = regression_loss(out, labels, cfg.regression_loss)
        regression = float(loss.detach())
        contrastive = 0.0
        if self.previous is not None and self.round_start is not None and cfg.moon_mu > 0:
            with torch.no_grad():
                z_glob = learner.forward_with_representation(self.round_start, images)[1]
                z_prev = learner.forward_with_representation(self.previous, images)[1]
            l_con = moon_contrastive(z, z_glob, z_prev, cfg.moon_tau)
            contrastive = float(l_con.detach())
            loss = loss + cfg.moon_mu * l_con
        loss.backward()
        learner.backbone_opt.step()
        return {"loss": float(loss.detach()), "regression": regression, "divergence": contrastive}

    def checkpoint_state(self, learner):
        if self.previous is None:
            return {}, {"previous": False}
        return {f"previous/{n}": v.detach().clone() for n, v in self.previous.state_dict().items()}, \
            {"previous": True}

    def restore_state(self, learner, tensors, meta):
        self.previous = None
        if meta.get("previous"):
            state = {n[len("previous/"):]: v for n, v in tensors.items() if n.startswith("previous/")}
            wanted = learner.backbone.state_dict()
            if sorted(state) != sorted(wanted):
                raise ValueError(f"MOON checkpoint: the previous local model has {len(state)} of "
                                 f"{len(wanted)} tensors")
            self.previous = frozen_copy(learner.backbone)
            self.previous.load_state_dict(state)


def frozen_copy(module: nn.Module) -> nn.Module:
    """A copy of ``module`` in eval mode (no dropout, BN running statistics) with no gradients."""
    frozen = copy.deepcopy(module)
    frozen.eval()
    frozen.requires_grad_(False)
    return frozen


def copy_weights(source: nn.Module, target: nn.Module) -> None:
    """Every parameter and buffer of ``source`` into ``target`` (same architecture)."""
    values = source.state_dict()
    with torch.no_grad():
        for name, value in target.state_dict().items():
            value.copy_(values[name])


@contextlib.contextmanager
def mode(module: nn.Module, train: bool) -> Iterator[None]:
    """``module`` in train or eval mode for the block, then back in the mode it was in."""
    was = module.training
    module.train(train)
    try:
        yield
    finally:
        module.train(was)


def moon_contrastive(z: torch.Tensor, z_glob: torch.Tensor, z_prev: torch.Tensor, tau: float) -> torch.Tensor:
    """MOON's l_con (Eq. 2), batch mean: -log(e^{sim(z, z_glob)/tau} / (e^{sim(z, z_glob)/tau}
    + e^{sim(z, z_prev)/tau})), sim the cosine similarity of the representations."""
    positive = torch.nn.functional.cosine_similarity(z, z_glob, dim=1)
    negative = torch.nn.functional.cosine_similarity(z, z_prev, dim=1)
    logits = torch.stack([positive, negative], dim=1) / tau
    return torch.mean(torch.logsumexp(logits, dim=1) - logits[:, 0])


def proximal_term(module: nn.Module, anchor: list[torch.Tensor], mu: float) -> torch.Tensor:
    """FedProx (Li et al., MLSys 2020, Eq. 2): mu/2 * ||w - w_t||^2 over the parameters."""
    terms = [torch.sum((p - a) ** 2) for p, a in zip(module.parameters(), anchor, strict=True)]
    return 0.5 * mu * torch.stack(terms).sum()


OBJECTIVES: dict[str, type[Objective]] = {cls.name: cls for cls in (Plain, FedProx, Cdl, Moon)}


# -- methods against client drift that exchange extra state (issue 15; arithmetic in learn/drift.py) --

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
        self.steps = 0  # local steps of this round so far (K)

    def begin_round(self, learner, round_k):
        self.correction = self.round_correction()
        self.start = [p.detach().clone() for p in learner.backbone.parameters()]
        self.gradient_sum = [z.clone() for z in self.zero]
        self.steps = 0

    def round_correction(self) -> list[torch.Tensor]:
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

    def end_round(self, learner, round_k):
        steps = self.steps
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

    def checkpoint_state(self, learner):
        return {f"client_control/{name}": t for name, t in zip(self.names, self.client_control, strict=True)}, {}

    def restore_state(self, learner, tensors, meta):
        self.client_control = [_state(tensors, f"client_control/{name}", self.name).clone().reshape(z.shape)
                               for name, z in zip(self.names, self.zero, strict=True)]


class GradientTracking(_DriftCorrected):
    """Gradient tracking (DSGT, Pu and Nedic 2021, adapt-then-combine, u local steps as in K-GT):
    local steps on g + (y_i - g_i^old); after them g_i^new = the round's mean local gradient, the
    message carries y_i + g_i^new - g_i^old, and the role hands back its mix by row i of A(k)."""

    name = "tracking"
    extra_state = drift.TRACKER

    def __init__(self, learner):
        super().__init__(learner)
        self.tracker = [z.clone() for z in self.zero]         # y_i (after mixing)
        self.old_gradient = [z.clone() for z in self.zero]    # g_i^old: the last round's estimate
        self.sent = [z.clone() for z in self.zero]            # y_i + g_i^new - g_i^old

    def round_correction(self):
        return [y - g for y, g in zip(self.tracker, self.old_gradient, strict=True)]

    def end_round(self, learner, round_k):
        new = self.local_gradient_estimate(learner, self.steps)
        self.sent = [drift.tracker_before_mixing(y, gn, go)
                     for y, gn, go in zip(self.tracker, new, self.old_gradient, strict=True)]
        self.old_gradient = new

    def outgoing(self):
        return self._named(self.extra_state, self.sent)

    def incoming(self, tensors):
        self.tracker = self._tensors(self.extra_state, tensors)

    def checkpoint_state(self, learner):
        out = {f"tracker/{name}": t for name, t in zip(self.names, self.tracker, strict=True)}
        out.update({f"old_gradient/{name}": t for name, t in zip(self.names, self.old_gradient, strict=True)})
        return out, {}

    def restore_state(self, learner, tensors, meta):
        self.tracker = [_state(tensors, f"tracker/{name}", self.name).clone().reshape(z.shape)
                        for name, z in zip(self.names, self.zero)]
        self.old_gradient = [_state(tensors, f"old_gradient/{name}", self.name).clone().reshape(z.shape)
                             for name, z in zip(self.names, self.zero)]


def _state(tensors: Mapping[str, torch.Tensor], name: str, algo: str) -> torch.Tensor:
    try:
        return tensors[name]
    except KeyError:
        raise ValueError(f"checkpoint lacks the {algo} objective's state {name!r}") from None


OBJECTIVES.update({cls.name: cls for cls in (Scaffold, GradientTracking)})


def objective_class(name: str) -> type[Objective]:
    try:
        return OBJECTIVES[name]
    except KeyError:
        raise ValueError(f"[run] algo: {name!r} is not one of {sorted(OBJECTIVES)}") from None
