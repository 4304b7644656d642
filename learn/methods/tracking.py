"""``tracking`` (DFL): gradient tracking, a tracker beside the backbone mixed like it (DSGT,
Pu and Nedic 2021; the arithmetic: learn/drift.py)."""

from __future__ import annotations

from fedcdl.learn.drift import TRACKER, DriftCorrected, saved_state, tracker_before_mixing
from fedcdl.learn.method import Method


class GradientTracking(DriftCorrected):
    """Gradient tracking (DSGT, Pu and Nedic 2021, adapt-then-combine, u local steps as in K-GT):
    local steps on g + (y_i - g_i^old); after them g_i^new = the round's mean local gradient, the
    message carries y_i + g_i^new - g_i^old, and the role hands back its mix by row i of A(k)."""

    name = "tracking"
    extra_state = TRACKER

    def __init__(self, learner):
        super().__init__(learner)
        self.tracker = [z.clone() for z in self.zero]         # y_i (after mixing)
        self.old_gradient = [z.clone() for z in self.zero]    # g_i^old: the last round's estimate
        self.sent = [z.clone() for z in self.zero]            # y_i + g_i^new - g_i^old

    def round_correction(self):
        return [y - g for y, g in zip(self.tracker, self.old_gradient, strict=True)]

    def end_round(self, learner, round_k):
        new = self.local_gradient_estimate(learner, self.steps)
        self.sent = [tracker_before_mixing(y, gn, go)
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
        self.tracker = [saved_state(tensors, f"tracker/{name}", self.name).clone().reshape(z.shape)
                        for name, z in zip(self.names, self.zero)]
        self.old_gradient = [saved_state(tensors, f"old_gradient/{name}", self.name).clone().reshape(z.shape)
                             for name, z in zip(self.names, self.zero)]


METHOD = Method("tracking", GradientTracking, modes=("dfl",), reference="Pu and Nedic, Math. Prog. 2021",
                summary="local steps on g + y_i - g_i; the tracker y is mixed by A(k) beside the backbone")
