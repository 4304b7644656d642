"""``cdl``: the Contrastive Divergence Loss of Do et al. (ICRA 2024) on a Siamese pair, in any
of its readings (docs/METHODS.md; the arithmetic is learn/cdl.py's).

L_b updates the backbone, L_s the sub-network (Eq. 3-5, 10-11); both CDL terms are off in
round 0. The readings: H on the steering output, the features before the head, or a fixed
random projection of them; H Bernoulli, Gaussian or softmax KL; the backbone's weight beta or
1, times lambda; the sub-network distilled (L_cd- only), a local expert (L_lr + L_cd-) or the
pre-mix snapshot of the previous round (no optimiser); seeded from the backbone after round 0
or left the untrained copy; targets in train or eval mode.
"""

from __future__ import annotations

from dataclasses import dataclass

from fedcdl.learn.cdl import BetaSchedule, PairViews, cdl_losses, cdl_terms, random_projection, residual_variance
from fedcdl.learn.method import Method, MethodSettings, Objective, copy_weights, mode, option, torch
from fedcdl.runtime.settings import ConfigError


@dataclass(frozen=True)
class CdlSettings(MethodSettings):
    beta: float = option(0.5, "weight beta in [0, 1]", low=0.0, high=1.0, flag="beta")
    beta_schedule: str = option("constant", "beta over the rounds", choices=("constant", "linear", "exp"),
                                flag="beta-schedule")
    beta_final: float = option(0.0, "beta in the last round (linear) / its floor (exp)", low=0.0, high=1.0)
    beta_rate: float = option(0.97, "exp: beta's factor per round", low=0.0, high=1.0, low_open=True)
    on: str = option("output", "where H applies: output | features (before the head) | projection (fixed random)",
                     choices=("output", "features", "projection"), flag="cdl-on")
    divergence: str = option("bernoulli", "H is bernoulli (KL of sigmoids) | gaussian (/2 sigma^2) | softmax (features)",
                             choices=("bernoulli", "gaussian", "softmax"), flag="cdl-divergence")
    temperature: float = option(1.0, "softmax: temperature T (the term is T^2-scaled)", low=0.0, high=1e3,
                                low_open=True, flag="cdl-temperature")
    projection_dim: int = option(64, "projection: its width", low=1, high=65_536, flag="cdl-projection-dim")
    weight: str = option("beta", "the backbone term's weight: beta (Eq. 3) | one (Eq. 10)", choices=("beta", "one"),
                         flag="cdl-weight")
    lam: float = option(1.0, "overall weight lambda of both CDL terms", low=0.0, high=1e6, flag="cdl-lambda")
    sub: str = option("distilled", "sub-network: distilled (Eq. 11) | expert (L_lr + L_cd-) | snapshot (pre-mix copy)",
                      choices=("distilled", "expert", "snapshot"), flag="cdl-sub")
    sub_init: str = option("after_round0", "sub-network start: after_round0 (backbone after round 0) | init (untrained)",
                           choices=("after_round0", "init"), flag="cdl-sub-init")
    target_mode: str = option("train", "the detached target in train | eval mode (no dropout)",
                              choices=("train", "eval"), flag="cdl-target-mode")

    def check(self) -> None:
        if self.divergence == "softmax" and self.on == "output":
            raise ConfigError("[method.cdl] divergence: 'softmax' needs a vector; the steering output is one "
                              "number (its softmax is always 1): set on to 'features' or 'projection'")


class Cdl(Objective):
    """The Siamese objective; ``self.settings`` is the run's :class:`CdlSettings`."""

    name = "cdl"
    siamese = True

    def __init__(self, learner):
        super().__init__(learner)
        cfg = self.settings
        self.beta = BetaSchedule(cfg.beta, cfg.beta_schedule, cfg.beta_final, learner.config.rounds, cfg.beta_rate)
        self.seed = learner.config.seed
        self.projection = None   # on = projection: built on first use, from the seed
        self.sigma2 = None       # gaussian: running sigma^2 of the backbone's residual
        self.sub_seeded = False  # after_round0: the sub-network is the round-0 backbone

    @classmethod
    def trains_sub_network(cls, settings):
        return settings.sub != "snapshot"

    # -- what H reads -----------------------------------------------------------------------
    def _views(self, learner, module, images):
        """(steering output, what H reads) of one forward pass of ``module``."""
        on = self.settings.on
        if on == "output":
            out = learner.forward(module, images)
            return out, out
        out, z = learner.forward_with_representation(module, images)
        if on == "features":
            return out, z
        if self.projection is None:
            self.projection = random_projection(z.shape[1], self.settings.projection_dim, self.seed)
        return out, z @ self.projection

    def _target(self, learner, module, images):
        """The other network's view as a detached target, in ``target_mode``."""
        with torch.no_grad(), mode(module, train=self.settings.target_mode == "train"):
            return self._views(learner, module, images)[1]

    # -- a step ---------------------------------------------------------------------------------
    def step(self, learner, images, labels, round_k):
        cfg = self.settings
        regression = self.train_cfg.regression_loss
        assert learner.sub_network is not None
        trains_sub = round_k > 0 and learner.sub_opt is not None
        learner.backbone_opt.zero_grad(set_to_none=True)
        if learner.sub_opt is not None:
            learner.sub_opt.zero_grad(set_to_none=True)
        out_b, h_b = self._views(learner, learner.backbone, images)
        if cfg.divergence == "gaussian":
            self.sigma2 = residual_variance(self.sigma2, out_b, labels)
        if round_k == 0:
            # Round 0: CDL is off and the sub-network is left alone (no forward, no BN update).
            terms = cdl_losses(out_b, out_b, labels, self.beta.at(round_k), cdl_on=False, regression=regression)
        else:
            terms = cdl_terms(self._pair(learner, images, out_b, h_b, trains_sub), labels, self.beta.at(round_k),
                              divergence_kind=cfg.divergence, weight=cfg.weight, lam=cfg.lam,
                              expert=cfg.sub == "expert", sigma2=1.0 if self.sigma2 is None else self.sigma2,
                              temperature=cfg.temperature, regression=regression)
        terms.total.backward()
        learner.backbone_opt.step()
        if trains_sub:
            learner.sub_opt.step()
        return {"loss": float(terms.backbone_loss.detach()), "regression": float(terms.regression.detach()),
                "divergence": float(terms.divergence), "sub_loss": float(terms.sub_network_loss.detach())}

    def _pair(self, learner, images, out_b, h_b, trains_sub) -> PairViews:
        sub = learner.sub_network
        eval_targets = self.settings.target_mode == "eval"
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
        cfg = self.settings
        if cfg.sub == "snapshot":
            copy_weights(learner.backbone, learner.sub_network)
        elif cfg.sub_init == "after_round0" and not self.sub_seeded:
            copy_weights(learner.backbone, learner.sub_network)
            if learner.sub_opt is not None:
                learner.sub_opt.state.clear()
        self.sub_seeded = True

    def own_models(self, learner):
        return {"model": learner.backbone, "sub_network": learner.sub_network}

    def checkpoint_state(self, learner):
        return {}, {"sigma2": self.sigma2, "sub_seeded": self.sub_seeded}

    def restore_state(self, learner, tensors, meta):
        self.sigma2 = meta.get("sigma2")
        self.sub_seeded = bool(meta.get("sub_seeded", True))  # an older checkpoint: never re-seed


def _needs_features(config, settings) -> str:
    return "" if settings.on == "output" else f"[method.cdl] on = {settings.on!r}"


METHOD = Method("cdl", Cdl, settings=CdlSettings, needs_features=_needs_features, reference="Do et al., ICRA 2024",
                summary="a Siamese pair: the backbone is pulled to a local sub-network by a divergence H, "
                        "in any of the paper's readings")
