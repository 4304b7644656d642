"""random:N[:SEED]: a synthetic underlay for scale runs, connected, reproducible, usable anywhere
a topology name is."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

from fedcdl.topologies import build_overlay, load_underlay
from fedcdl.topologies.underlay import great_circle_km, random_underlay


def test_random_underlays_are_connected_sparse_and_reproducible():
    u = load_underlay("random:200")
    assert u.num_silos == 200 and nx.is_connected(u.graph)
    assert 199 <= u.num_links <= 3 * 200  # the spanning tree plus at most two nearest neighbours each
    assert min(d for _, _, d in u.links) > 0
    for a, b, km in u.links[:20]:
        assert km == pytest.approx(great_circle_km(*u.positions[a], *u.positions[b]))
    again = random_underlay(200, 0)
    assert again.links == u.links and np.array_equal(again.positions, u.positions)
    assert load_underlay("random:200:1").links != u.links
    assert load_underlay("RANDOM:200") is u  # cached, case-insensitive like the built-ins


def test_each_site_links_its_two_nearest_neighbours():
    u = random_underlay(40, 3)
    km = np.array([[great_circle_km(*u.positions[i], *u.positions[j]) for j in range(40)] for i in range(40)])
    for i in range(40):
        for j in np.argsort(km[i])[1:3]:
            assert u.graph.has_edge(i, int(j)), (i, int(j))


def test_a_run_on_a_random_underlay_gets_its_silo_count_and_an_overlay():
    from fedcdl.launch.data import topology_silos

    assert topology_silos("random:12:5") == 12
    ring = build_overlay("random:12:5", "ring")
    assert ring.cycle_time_ms > 0


@pytest.mark.parametrize("spec", ["random:", "random:x", "random:10:y", "random:10:1:2"])
def test_a_malformed_spec_says_what_is_expected(spec):
    with pytest.raises(ValueError, match="expected random:N or random:N:SEED"):
        load_underlay(spec)


@pytest.mark.parametrize("silos", [1, 1001])
def test_a_size_out_of_range_is_refused(silos):
    with pytest.raises(ValueError, match="expected 2..1000"):
        load_underlay(f"random:{silos}")
