"""The DFL silo role's own rules, on stand-ins (its rounds run in test_engine and over Zenoh)."""

from __future__ import annotations

from types import SimpleNamespace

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
