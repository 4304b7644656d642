"""FedBN: a silo's BatchNorm layers come back at the start of each round, the rest is federated."""

from __future__ import annotations

import torch

from learner_support import small_learner, state_copy, same_state
from fedcdl.learn.methods.fedbn import batch_norm_names


def test_the_local_batch_norm_survives_whatever_the_federation_brings(toy, tmp_path):
    learner = small_learner(toy, "fedbn")
    names = batch_norm_names(learner.backbone)
    assert names and any(n.endswith("running_mean") for n in names) and any(n.endswith("weight") for n in names)
    learner.train_round(0)  # end_round keeps this silo's BN
    mine = state_copy(learner.backbone)
    brought = {name: value + 1 if value.is_floating_point() else value for name, value in mine.items()}
    learner.backbone.load_state_dict(brought)  # what a mix or a global model would bring
    learner.objective.begin_round(learner, 1)
    now = state_copy(learner.backbone)
    assert same_state({n: now[n] for n in names}, {n: mine[n] for n in names})  # BN: the silo's own
    others = [n for n in now if n not in names]
    assert others and all(torch.equal(now[n], brought[n]) for n in others)  # the rest: the federation's


def test_its_local_batch_norm_is_checkpointed(toy):
    learner = small_learner(toy, "fedbn")
    learner.train_round(0)
    tensors, meta = learner.objective.checkpoint_state(learner)
    other = small_learner(toy, "fedbn")
    other.objective.restore_state(other, tensors, meta)
    assert same_state(other.objective.local, learner.objective.local)
