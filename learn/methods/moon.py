"""``moon``: L_lr + mu * l_con, MOON's model-contrastive loss (Li, He, Song, CVPR 2021, Eq. 3),
on the features the head reads."""

from __future__ import annotations

from dataclasses import dataclass

from fedcdl.learn.cdl import regression_loss
from fedcdl.learn.method import Method, MethodSettings, Objective, frozen_copy, option, torch


@dataclass(frozen=True)
class MoonSettings(MethodSettings):
    mu: float = option(1.0, "weight mu of l_con (the paper's for CIFAR-100 and Tiny-ImageNet; 5 for CIFAR-10)",
                       low=0.0, high=1e6, flag="moon-mu")
    tau: float = option(0.5, "temperature tau", low=0.0, high=1e3, low_open=True, flag="moon-tau")


class Moon(Objective):
    """z: this model's features, z_glob: the frozen model the round started from (SFL: the global
    model; DFL: the mixed one), z_prev: this silo's frozen model after its previous round's
    local steps (before mixing). Round 0 has no previous model: l_con is off."""

    name = "moon"

    def __init__(self, learner):
        super().__init__(learner)
        self.round_start = None
        self.previous = None

    def begin_round(self, learner, round_k):
        self.round_start = frozen_copy(learner.backbone)

    def end_round(self, learner, round_k):
        self.previous = frozen_copy(learner.backbone)

    def step(self, learner, images, labels, round_k):
        cfg = self.settings
        learner.backbone_opt.zero_grad(set_to_none=True)
        out, z = learner.forward_with_representation(learner.backbone, images)
        loss = regression_loss(out, labels, self.train_cfg.regression_loss)
        regression = float(loss.detach())
        contrastive = 0.0
        if self.previous is not None and self.round_start is not None and cfg.mu > 0:
            with torch.no_grad():
                z_glob = learner.forward_with_representation(self.round_start, images)[1]
                z_prev = learner.forward_with_representation(self.previous, images)[1]
            l_con = moon_contrastive(z, z_glob, z_prev, cfg.tau)
            contrastive = float(l_con.detach())
            loss = loss + cfg.mu * l_con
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


def moon_contrastive(z, z_glob, z_prev, tau: float):
    """MOON's l_con (Eq. 2), batch mean: -log(e^{sim(z, z_glob)/tau} / (e^{sim(z, z_glob)/tau}
    + e^{sim(z, z_prev)/tau})), sim the cosine similarity of the representations."""
    positive = torch.nn.functional.cosine_similarity(z, z_glob, dim=1)
    negative = torch.nn.functional.cosine_similarity(z, z_prev, dim=1)
    logits = torch.stack([positive, negative], dim=1) / tau
    return torch.mean(torch.logsumexp(logits, dim=1) - logits[:, 0])


METHOD = Method("moon", Moon, settings=MoonSettings, reference="Li, He, Song, CVPR 2021",
                needs_features=lambda config, settings: "[run] algo = 'moon'",
                summary="L_lr + mu l_con: the features pulled to the round's start model and pushed "
                        "from the silo's previous one")
