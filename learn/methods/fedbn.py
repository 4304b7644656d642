"""``fedbn``: BatchNorm stays local (Li, Jiang, Zhang, Kamp, Dou, "FedBN: Federated Learning on
Non-IID Features via Local Batch Normalization", ICLR 2021).

Plain local steps; every BatchNorm layer's affine parameters and running statistics are the
silo's own: at the start of each round the silo puts back the ones it ended its last round's
local steps with, over whatever the global or mixed model brought, so only the other layers
are federated. The message still carries the BN tensors (the wire holds the whole model);
they are never taken in. SFL's evaluated global model holds the averaged ones.
"""

from __future__ import annotations

from fedcdl.learn.method import Method, Objective, torch
from fedcdl.learn.methods.plain import Plain


def batch_norm_names(module) -> list[str]:
    """The state names of every BatchNorm layer (weight, bias, running statistics, counter)."""
    norms = {name for name, child in module.named_modules() if isinstance(child, torch.nn.modules.batchnorm._BatchNorm)}
    return [name for name in module.state_dict() if name.rpartition(".")[0] in norms]


class FedBN(Plain):
    name = "fedbn"

    def __init__(self, learner):
        super().__init__(learner)
        self.names = batch_norm_names(learner.backbone)
        self.local = None  # this silo's BN tensors after its last round's local steps

    def begin_round(self, learner, round_k):
        if self.local is None:
            return
        state = learner.backbone.state_dict()
        with torch.no_grad():
            for name in self.names:
                state[name].copy_(self.local[name])

    def end_round(self, learner, round_k):
        state = learner.backbone.state_dict()
        self.local = {name: state[name].detach().clone() for name in self.names}

    def own_models(self, learner):
        """The silo's own model: the federated layers it ends with, its own BatchNorm layers."""
        import copy

        own = copy.deepcopy(learner.backbone)
        if self.local is not None:
            state = own.state_dict()
            with torch.no_grad():
                for name in self.names:
                    state[name].copy_(self.local[name])
        return {"model": own}

    def checkpoint_state(self, learner):
        if self.local is None:
            return {}, {"local": False}
        return {f"local_bn/{name}": value for name, value in self.local.items()}, {"local": True}

    def restore_state(self, learner, tensors, meta):
        self.local = None
        if meta.get("local"):
            self.local = {name: tensors[f"local_bn/{name}"].clone() for name in self.names}


METHOD = Method("fedbn", FedBN, modes=("sfl", "dfl"), reference="Li et al., ICLR 2021",
                summary="plain local steps; every BatchNorm layer's parameters and statistics stay the silo's "
                        "own, the other layers are federated")
