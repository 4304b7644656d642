"""Ditto: the federated model steps as plain's would, the personal model on its pulled loss."""

from __future__ import annotations

import torch

from learner_support import small_learner, state_copy, same_state


def test_the_federated_model_steps_as_plain_and_the_personal_one_is_pulled_to_the_round_start(toy):
    ditto, plain = small_learner(toy, "ditto"), small_learner(toy, "plain")
    assert same_state(state_copy(ditto.backbone), state_copy(plain.backbone))
    ditto.train_round(0)
    plain.train_round(0)
    assert same_state(state_copy(ditto.backbone), state_copy(plain.backbone))  # w: plain's steps exactly
    assert not same_state(state_copy(ditto.sub_network), state_copy(ditto.backbone))


def test_a_large_lambda_keeps_the_personal_model_near_the_federated_start(toy):
    def drift(lam):
        learner = small_learner(toy, "ditto", local_steps=5, **{"method.ditto.lam": lam})
        start = [p.detach().clone() for p in learner.backbone.parameters()]
        learner.train_round(0)
        return sum(float(torch.sum((p - s) ** 2)) for p, s in zip(learner.sub_network.parameters(), start))

    assert drift(1000.0) < drift(0.0)
