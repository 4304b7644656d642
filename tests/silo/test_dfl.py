"""The DFL silo role's own rules, on stand-ins (its rounds run in test_engine and over Zenoh)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from fedcdl.silo.base import RoundRecord, SiloRole
from fedcdl.silo.dfl import DflSilo


def test_a_dfl_silo_republishes_its_last_two_rounds_to_a_neighbour_that_came_back():
    """What the channel keeps is what the DFL role sends: a neighbour back after a broken link
    gets our last two rounds; one that is no neighbour of ours gets nothing."""
    calls: list[dict] = []
    silo = SimpleNamespace(name="silo-1", expected_peers=lambda: {"silo-0", "silo-2"},
                           channel=SimpleNamespace(republish=lambda **kw: calls.append(kw)))
    DflSilo._peers_returned(silo, {"silo-7"})
    assert calls == []
    DflSilo._peers_returned(silo, {"silo-2"})
    assert calls == [{"frames": 2}]


def test_a_round_is_published_after_a_look_at_the_tokens():
    """A link that broke and re-formed while we trained: the look before publishing finds the
    neighbour's token declared again and republishes our last frames first, so the neighbour
    gets the round it missed before this round's frame (which would otherwise tell it that the
    missed one is lost: 'ahead')."""
    sent: list[str] = []
    channel = SimpleNamespace(republish=lambda frames: sent.append(f"republish {frames}"),
                              send=lambda key, kind, round_k, tensors, **kw: sent.append(f"send {round_k}")
                              or SimpleNamespace(t_encode=0.0, t_publish=0.0, nbytes=1))
    silo = SimpleNamespace(name="silo-1", expected_peers=lambda: {"silo-2"}, channel=channel, clock=lambda: 0.0,
                           config=SimpleNamespace(bus_run="r"),
                           learner=SimpleNamespace(backbone_arrays=lambda: {"w": np.zeros(1, np.float32)}, samples=3,
                                                   objective=SimpleNamespace(outgoing=lambda: {})))
    silo.liveness = lambda: DflSilo._peers_returned(silo, {"silo-2"})  # the look: silo-2's token came back
    SiloRole._publish_weights(silo, 4, RoundRecord(1, 4))
    assert sent == ["republish 2", "send 4"]
