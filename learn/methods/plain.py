"""``plain``: L_lr (MSE or MAE) on the backbone, and the step every gradient method builds on."""

from __future__ import annotations

from typing import Any

from fedcdl.learn.cdl import regression_loss
from fedcdl.learn.method import Method, Objective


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

    def correct_gradients(self, learner: Any) -> None:
        """Change the backbone's gradients before the optimiser step (SCAFFOLD, tracking); by default none."""

    def extra_loss(self, learner: Any) -> Any:
        """A term added to L_lr (FedProx's proximal term); None: nothing."""
        return None


METHOD = Method("plain", Plain, summary="L_lr on the backbone; FedAvg in SFL, consensus mixing in DFL")
