"""``scaffold`` (SFL): SCAFFOLD's drift-corrected local steps, control variates beside the
backbone (Karimireddy et al., ICML 2020; the arithmetic and the server's half: learn/drift.py)."""

from __future__ import annotations

from fedcdl.learn.drift import (CONTROL, DriftCorrected, ScaffoldServer, saved_state, scaffold_client_control)
from fedcdl.learn.method import Method


class Scaffold(DriftCorrected):
    """SCAFFOLD (Karimireddy et al., ICML 2020, Algorithm 1): local steps on g - c_i + c; after them
    c_i+ = c_i - c + (x - y_i) / (K lr) (option II); the update carries delta c_i = c_i+ - c_i."""

    name = "scaffold"
    extra_state = CONTROL
    server_rule = ScaffoldServer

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
        if self.plain_sgd:  # the paper's option II, literally
            new = [scaffold_client_control(ci, c, x, p.detach(), steps, self.train_cfg.lr)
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
        self.client_control = [saved_state(tensors, f"client_control/{name}", self.name).clone().reshape(z.shape)
                               for name, z in zip(self.names, self.zero, strict=True)]


METHOD = Method("scaffold", Scaffold, modes=("sfl",), reference="Karimireddy et al., ICML 2020",
                summary="local steps on g - c_i + c; the server keeps c, the silos their c_i")
