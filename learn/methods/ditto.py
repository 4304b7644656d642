"""``ditto``: a personalised model per silo, pulled to the federated one (Li, Hu, Beirami, Smith,
"Ditto: Fair and Robust Federated Learning Through Personalization", ICML 2021, Algorithm 1).

Each local step trains the federated model w on L_lr, as ``plain`` does (it is what is sent,
mixed or aggregated), and the silo's personal model v on L_lr(v) + lambda/2 ||v - w_t||^2,
w_t the federated model the round started from (SFL: the global model; DFL: the mixed one).
v never leaves the silo (it is the learner's second network, checkpointed with it).
"""

from __future__ import annotations

from dataclasses import dataclass

from fedcdl.learn.cdl import regression_loss
from fedcdl.learn.method import Method, MethodSettings, Objective, option
from fedcdl.learn.methods.fedprox import proximal_term


@dataclass(frozen=True)
class DittoSettings(MethodSettings):
    lam: float = option(0.1, "weight lambda of the personal model's pull to the federated one", low=0.0,
                        high=1e6, flag="ditto-lambda")


class Ditto(Objective):
    name = "ditto"
    siamese = True  # the learner's sub-network is the personal model v

    def __init__(self, learner):
        super().__init__(learner)
        self.anchor = None

    def begin_round(self, learner, round_k):
        self.anchor = [p.detach().clone() for p in learner.backbone.parameters()]

    def step(self, learner, images, labels, round_k):
        kind = self.train_cfg.regression_loss
        learner.backbone_opt.zero_grad(set_to_none=True)
        loss = regression_loss(learner.forward(learner.backbone, images), labels, kind)
        loss.backward()
        learner.backbone_opt.step()
        learner.sub_opt.zero_grad(set_to_none=True)
        personal = regression_loss(learner.forward(learner.sub_network, images), labels, kind)
        pulled = personal + proximal_term(learner.sub_network, self.anchor, self.settings.lam) \
            if self.settings.lam > 0 else personal
        pulled.backward()
        learner.sub_opt.step()
        return {"loss": float(loss.detach()), "regression": float(loss.detach()),
                "sub_loss": float(pulled.detach()), "divergence": float(personal.detach())}


    def own_models(self, learner):
        """The silo's own model is its personal model v (the federated one is the fleet's)."""
        return {"model": learner.sub_network}


METHOD = Method("ditto", Ditto, modes=("sfl", "dfl"), settings=DittoSettings, reference="Li et al., ICML 2021",
                summary="the federated model trains as plain; a personal model per silo trains on L_lr + "
                        "lambda/2 \\|v - w_t\\|^2 and never leaves it")
