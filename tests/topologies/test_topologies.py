"""topologies/: built-in data, delay model, Karp, overlays, consensus matrices, the CLI."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path

import networkx as nx
import numpy as np
import pytest

from fedcdl.topologies import (DRONET_BACKBONE_BITS, MARFOQ_DELAY, NETWORKS, OVERLAYS, DelayModel, build_overlay,
                        cycle_time_ms, load_underlay, max_cycle_mean)
from fedcdl.topologies.matcha import matchings_of, misra_gries_colouring, round_robin_matchings
from fedcdl.topologies.spanning import christofides_tour, cube_hamiltonian_path, tour_length
from fedcdl.topologies.overlays import _Pairs

REPO = Path(__file__).resolve().parents[2]

# docs/DESIGN.md test vectors: star, MST, delta-MBST, ring (ms), M=44,961,717, T_c=25.4, core 1e9, access 1e10
VECTORS = {
    "gaia": (390.9, 138.1, 138.1, 118.1),
    "amazon_us": (288.1, 89.7, 89.7, 81.3),
    "geantdistance": (622.3, 101.0, 101.0, 109.0),
    "exodus": (911.9, 145.3, 145.3, 103.9),
    "ebone": (901.7, 121.8, 121.8, 95.3),
}
SIZES = {"gaia": 11, "amazon_us": 22, "geantdistance": 40, "exodus": 79, "ebone": 87}


# Invariants of the committed data files (no outside file needed): silos, links, total link
# length in km, and the sha256 of the canonical JSON. `python -m fedcdl.topologies.tools_build_data
# REFERENCE_DIR --check` is what compares them with the reference GML files.
DATA_INVARIANTS = {
    "gaia": (11, 55, 527888.631, "b3d0bd8c60f75396f155ccd8c6e940473a67b02bc456edc775237524e221ed11"),
    "amazon_us": (22, 231, 497782.214, "a7fc2ced1cd97ae0c04439a19b62a4180e5936007e418669cc94f063f5874d81"),
    "geantdistance": (40, 61, 65930.890, "f0d565f5474a3ad919b8d32cfc62f9a73fcafd2e6b53294eb1341ebb434adfa0"),
    "exodus": (79, 147, 120474.700, "95cf074c8afbc86cb5a77f0d4be00c5544d0c927d27bb5c69952d73c9c89af3b"),
    "ebone": (87, 161, 52777.724, "014cce327cfbd991a73c80100302f435e415b9e1e6e4f89660788df949a7161a"),
}


def gml_of(data: dict) -> str:
    """A Topology-Zoo-style GML of a data file: what the reference folder holds, rebuilt."""
    lines = ["graph ["]
    for node in data["nodes"]:
        label = "".join(c if ord(c) < 128 else f"&#{ord(c)};" for c in node["name"])  # GML is ASCII
        lines += ["  node [", f"    id {node['id']}", f'    label "{label}"']
        if "latitude" in node:
            lines += [f"    Latitude {node['latitude']!r}", f"    Longitude {node['longitude']!r}"]
        lines.append("  ]")
    for u, v, km in data["edges"]:
        lines += ["  edge [", f"    source {u}", f"    target {v}", f"    distance {km!r}", "  ]"]
    return "\n".join(lines + ["]"]) + "\n"


def committed(name: str) -> dict:
    from fedcdl.topologies.tools_build_data import DATA_DIR

    return json.loads((DATA_DIR / f"{name}.json").read_text(encoding="utf-8"))


# ------------------------------------------------------------------ data


@pytest.mark.parametrize("name", NETWORKS)
def test_builtin_data_keeps_its_pinned_invariants(name):
    from fedcdl.topologies.tools_build_data import data_digest

    silos, links, total_km, digest = DATA_INVARIANTS[name]
    underlay = load_underlay(name)
    assert underlay.name == name and underlay.num_silos == SIZES[name] == silos
    assert underlay.num_links == links
    assert sum(km for _, _, km in underlay.links) == pytest.approx(total_km, abs=1e-3)
    assert nx.is_connected(underlay.graph)
    assert data_digest(committed(name)) == digest


def test_build_tool_writes_and_checks_the_data_files(tmp_path, capsys):
    """The tool turns GML files into the committed JSON files, byte for byte, and --check
    names a file that no longer matches."""
    from fedcdl.topologies.tools_build_data import DATA_DIR, main

    reference = tmp_path / "networks"
    reference.mkdir()
    for name in NETWORKS:
        (reference / f"{name}.gml").write_text(gml_of(committed(name)), encoding="utf-8")
    out = tmp_path / "data"
    assert main([str(reference), "--out", str(out)]) == 0
    for name in NETWORKS:
        assert (out / f"{name}.json").read_bytes() == (DATA_DIR / f"{name}.json").read_bytes(), name
    assert main([str(reference), "--check"]) == 0
    changed = committed("gaia")
    changed["edges"][0][2] += 1.0
    (reference / "gaia.gml").write_text(gml_of(changed), encoding="utf-8")
    capsys.readouterr()
    assert main([str(reference), "--check"]) == 1
    assert "gaia.json: differs" in capsys.readouterr().err
    assert main([str(tmp_path / "nowhere"), "--check"]) == 2


def test_gml_path_alias_and_bad_input(tmp_path):
    assert load_underlay("nws") is load_underlay("amazon_us")
    gaia_gml = tmp_path / "gaia.gml"
    gaia_gml.write_text(gml_of(committed("gaia")))
    from_gml = load_underlay(gaia_gml)
    assert from_gml.node_names == load_underlay("gaia").node_names
    assert from_gml.num_links == 55
    with pytest.raises(ValueError, match="unknown network 'atlantis'"):
        load_underlay("atlantis")
    with pytest.raises(ValueError, match="not found"):
        load_underlay(tmp_path / "missing.gml")
    broken = tmp_path / "broken.gml"
    broken.write_text("graph [ node [ id 0 ")
    with pytest.raises(ValueError, match="broken.gml"):
        load_underlay(broken)
    split = tmp_path / "split.gml"
    split.write_text(gml_of({"nodes": [{"id": i, "name": f"n{i}"} for i in range(4)],
                             "edges": [[0, 1, 10.0], [2, 3, 10.0]]}))
    with pytest.raises(ValueError, match="not connected"):
        load_underlay(split)
    no_distance = tmp_path / "nodist.gml"
    no_distance.write_text("graph [ node [ id 0 label \"a\" ] node [ id 1 label \"b\" ] edge [ source 0 target 1 ] ]")
    with pytest.raises(ValueError, match="no 'distance'"):
        load_underlay(no_distance)


def test_great_circle_when_gml_has_only_coordinates(tmp_path):
    path = tmp_path / "geo.gml"
    path.write_text("graph [ node [ id 0 label \"Paris\" Latitude 48.8566 Longitude 2.3522 ] "
                    "node [ id 1 label \"London\" Latitude 51.5074 Longitude -0.1278 ] "
                    "edge [ source 0 target 1 ] ]")
    underlay = load_underlay(path)
    assert underlay.graph[0][1]["distance_km"] == pytest.approx(343.5, abs=1.0)


# ------------------------------------------------------------------ delay model and Karp


def test_delay_model_validation_and_constants():
    assert DRONET_BACKBONE_BITS == 32 * (314_657 + 704) == 10_091_552
    for field in ("model_bits", "compute_ms", "access_bps", "core_bps"):
        for bad in (0, -1.0, float("nan"), float("inf"), "x"):
            with pytest.raises(ValueError, match=field):
                DelayModel(**{field: bad})
    with pytest.raises(Exception):
        MARFOQ_DELAY.model_bits = 1  # frozen


def _brute_max_cycle_mean(weights):
    graph = nx.DiGraph()
    n = len(weights)
    graph.add_nodes_from(range(n))
    for i, j in itertools.product(range(n), repeat=2):
        if np.isfinite(weights[i, j]):
            graph.add_edge(i, j)
    best = -np.inf
    for cycle in nx.simple_cycles(graph):
        total = sum(weights[cycle[k], cycle[(k + 1) % len(cycle)]] for k in range(len(cycle)))
        best = max(best, total / len(cycle))
    return best


def test_karp_matches_brute_force_cycle_enumeration():
    rng = np.random.default_rng(7)
    for trial in range(200):
        n = int(rng.integers(1, 7))
        weights = np.where(rng.random((n, n)) < rng.uniform(0.2, 0.8), rng.uniform(-5, 20, (n, n)), -np.inf)
        expected = _brute_max_cycle_mean(weights)
        if np.isinf(expected):
            assert max_cycle_mean(weights) == -np.inf
        else:
            assert max_cycle_mean(weights) == pytest.approx(expected, abs=1e-9), trial


# ------------------------------------------------------------------ test vectors


@pytest.mark.parametrize("name", NETWORKS)
def test_marfoq_test_vectors(name):
    star, mst, mbst, ring = VECTORS[name]
    assert cycle_time_ms(name, "star", MARFOQ_DELAY) == pytest.approx(star, abs=0.1)
    assert cycle_time_ms(name, "mst", MARFOQ_DELAY) == pytest.approx(mst, abs=0.1)
    pairs = _Pairs(load_underlay(name), MARFOQ_DELAY)
    weights = MARFOQ_DELAY.compute_ms + pairs.latency_ms + np.maximum(MARFOQ_DELAY.upload_ms, pairs.transfer_ms)
    np.fill_diagonal(weights, 0.0)
    # Lower bounds no overlay of its kind can beat, so a cycle time of 0 (or any too-good value)
    # fails: a tree's cycle time is at least its worst 2-cycle, and no spanning tree has a
    # smaller worst edge than the minimum spanning tree (the bottleneck property); a ring's is
    # its tour length / n, and a tour is longer than the minimum spanning tree.
    mst = nx.minimum_spanning_tree(nx.from_numpy_array((weights + weights.T) / 2))
    bottleneck = max(d["weight"] for _, _, d in mst.edges(data=True))
    mst_total = mst.size(weight="weight")
    assert bottleneck - 1e-9 <= cycle_time_ms(name, "mbst", MARFOQ_DELAY) <= mbst + 0.1
    assert mst_total / SIZES[name] - 1e-9 <= cycle_time_ms(name, "ring", MARFOQ_DELAY) <= ring + 0.1
    # Christofides alone (before 2-opt) reproduces the published ring
    tour = christofides_tour(weights)
    assert sorted(tour) == list(range(SIZES[name]))
    assert tour_length(weights, tour) / SIZES[name] == pytest.approx(ring, abs=0.1)


# ------------------------------------------------------------------ the model at other capacities


def _independent_pairs(underlay):
    """Latency and hop count from networkx directly, not through topologies' arrays."""
    lengths = dict(nx.all_pairs_dijkstra(underlay.graph, weight="distance_km"))
    latency, hops = {}, {}
    for i, (dist, paths) in lengths.items():
        for j in dist:
            latency[i, j] = 0.0085 * dist[j] + 4
            hops[i, j] = len(paths[j]) - 1
    return latency, hops


def _brute_cycle_time(edges, latency, transfer, delay):
    """Edge-delay formula written out, then brute-force cycle enumeration."""
    out_deg, in_deg = {}, {}
    for u, v in edges:
        out_deg[u] = out_deg.get(u, 0) + 1
        in_deg[v] = in_deg.get(v, 0) + 1
    t_up = delay.model_bits / delay.access_bps * 1000
    graph = nx.DiGraph()
    for u, v in edges:
        d = delay.compute_ms + latency[u, v] + max(out_deg[u] * t_up, in_deg[v] * t_up, transfer[u, v])
        graph.add_edge(u, v, delay=d)
    best = -np.inf
    for cycle in nx.simple_cycles(graph):
        total = sum(graph[cycle[k]][cycle[(k + 1) % len(cycle)]]["delay"] for k in range(len(cycle)))
        best = max(best, total / len(cycle))
    return best


@pytest.fixture(scope="module")
def small_network(tmp_path_factory):
    """A 7-silo GML with a chain, a shortcut and a same-city (0 km) link."""
    path = tmp_path_factory.mktemp("net") / "small.gml"
    nodes = " ".join(f'node [ id {i} label "s{i}" ]' for i in range(7))
    links = [(0, 1, 800), (1, 2, 300), (2, 3, 0), (3, 4, 1200), (4, 5, 500), (5, 6, 900), (6, 0, 2500), (1, 4, 1400)]
    edges = " ".join(f"edge [ source {u} target {v} distance {d} ]" for u, v, d in links)
    path.write_text(f"graph [ {nodes} {edges} ]")
    return load_underlay(path)


@pytest.mark.parametrize("access_bps", [1e10, 1e9, 1e8])
@pytest.mark.parametrize("overlay", ["ring", "mst", "mbst", "complete", "star"])
def test_cycle_time_follows_the_model(small_network, overlay, access_bps):
    delay = DelayModel(model_bits=MARFOQ_DELAY.model_bits, compute_ms=25.4, access_bps=access_bps, core_bps=1e9)
    built = build_overlay(small_network, overlay, delay)
    latency, hops = _independent_pairs(small_network)
    transfer = {pair: delay.model_bits * h / delay.core_bps * 1000 for pair, h in hops.items() if h}
    if overlay != "star":
        expected = _brute_cycle_time(built.edges, latency, transfer, delay)
        assert built.cycle_time_ms == pytest.approx(expected, rel=1e-12)
        return
    # star: spokes follow Dijkstra on T_c + l + M/A; latency summed, bandwidth of the last hop
    server = built.server
    graph = nx.Graph()
    for (i, j), lat in latency.items():
        if i != j:
            graph.add_edge(i, j, weight=delay.compute_ms + lat + transfer[i, j])
    paths = nx.single_source_dijkstra_path(graph, server, weight="weight")
    spoke_latency, spoke_transfer = {}, {}
    for node, path in paths.items():
        if node != server:
            path_latency = sum(latency[a, b] for a, b in zip(path, path[1:]))
            for pair in ((server, node), (node, server)):
                spoke_latency[pair], spoke_transfer[pair] = path_latency, transfer[path[-2], path[-1]]
    tau = _brute_cycle_time(built.edges, spoke_latency, spoke_transfer, delay)
    assert built.cycle_time_ms == pytest.approx(2 * (tau - 25.4) + 25.4, rel=1e-12)


@pytest.mark.parametrize("name", ["gaia", "amazon_us", "geantdistance"])
def test_cycle_time_monotone_in_capacities_and_shifts_with_compute(name):
    for overlay in ("star", "ring", "mst", "mbst", "complete"):
        fixed = build_overlay(name, overlay, MARFOQ_DELAY)
        pairs = {access: _Pairs(fixed.underlay, DelayModel(MARFOQ_DELAY.model_bits, 25.4, access, 1e9))
                 for access in (1e8, 1e9, 1e10)}
        if overlay != "star":  # the same edges evaluated at falling access capacity take longer
            times = [pairs[a].cycle_time(fixed.edges) for a in (1e10, 1e9, 1e8)]
            assert times[0] <= times[1] <= times[2]
            assert times[2] > times[0]
        rebuilt = [cycle_time_ms(name, overlay, DelayModel(MARFOQ_DELAY.model_bits, 25.4, a, 1e9))
                   for a in (1e10, 1e9, 1e8)]
        if overlay in ("star", "mst", "complete"):  # structure does not depend on access capacity
            assert rebuilt[0] <= rebuilt[1] <= rebuilt[2]
        slower = DelayModel(MARFOQ_DELAY.model_bits, 25.4 + 100.0, 1e10, 1e9)
        if overlay in ("mst", "complete"):  # same edges, every delay + 100 ms (star re-routes: T_c weighs hops)
            assert cycle_time_ms(name, overlay, slower) == pytest.approx(fixed.cycle_time_ms + 100.0, abs=1e-9)
    # star at 1e8: the server's access link carries N - 1 models each way and dominates
    n = SIZES[name]
    star = cycle_time_ms(name, "star", DelayModel(MARFOQ_DELAY.model_bits, 25.4, 1e8, 1e9))
    assert star >= 2 * (n - 1) * MARFOQ_DELAY.model_bits / 1e8 * 1000


# ------------------------------------------------------------------ consensus matrices


def test_a_time_varying_matrix_is_drawn_once_per_round_and_handed_out_as_a_copy():
    built = build_overlay("gaia", "matcha", MARFOQ_DELAY)
    first = built.consensus_matrix(4)
    first[:] = 0.0  # the caller's copy; the overlay's A(4) is not touched
    again = built.consensus_matrix(4)
    np.testing.assert_allclose(again.sum(axis=1), 1.0, atol=1e-12)
    assert np.array_equal(again, built.schedule.matrix(4))
    assert built.in_neighbours(0, 4) == [j for j in range(built.num_silos) if j != 0 and again[0, j] > 1e-9]
    for k in range(20):  # a bounded cache: old rounds are drawn again, identically
        built.consensus_matrix(k)
    assert len(built._recent) <= 8 and np.array_equal(built.consensus_matrix(4), again)


@pytest.mark.parametrize("name", NETWORKS)
def test_every_consensus_matrix(name):
    for overlay in OVERLAYS:
        built = build_overlay(name, overlay, MARFOQ_DELAY)
        n = built.num_silos
        assert built.network == name and built.name == overlay and n == SIZES[name]
        assert 0.0 < built.spectral_gap <= 1.0 + 1e-12
        rounds = [0, 1, 7] if built.time_varying else [0, 5]
        for k in rounds:
            matrix = built.consensus_matrix(k)
            assert matrix.shape == (n, n) and matrix.dtype == np.float64
            np.testing.assert_allclose(matrix.sum(axis=1), 1.0, atol=1e-12)
            np.testing.assert_allclose(matrix.sum(axis=0), 1.0, atol=1e-12)
            for i in range(n):
                assert built.in_neighbours(i, k) == [j for j in range(n) if j != i and matrix[i, j] > 1e-9]
                assert built.out_neighbours(i, k) == [j for j in range(n) if j != i and matrix[j, i] > 1e-9]
        edges = set(built.edges)
        matrix = built.expected_matrix()
        support = {(j, i) for i in range(n) for j in range(n) if i != j and abs(matrix[i, j]) > 1e-12}
        if overlay == "star":
            assert built.server is not None and support == {(i, j) for i in range(n) for j in range(n) if i != j}
            np.testing.assert_allclose(matrix, np.full((n, n), 1.0 / n))
            assert edges == {(built.server, j) for j in range(n) if j != built.server} | \
                {(j, built.server) for j in range(n) if j != built.server}
            continue
        assert built.server is None
        assert support == edges
        if overlay == "ring":
            assert all(len(built.in_neighbours(i)) == 1 for i in range(n))
            assert nx.is_strongly_connected(nx.DiGraph(built.edges)) and len(edges) == n
            np.testing.assert_allclose(np.diag(matrix), 0.5)
        else:
            np.testing.assert_allclose(matrix, matrix.T, atol=1e-12)
            assert nx.is_connected(nx.Graph(list(edges))) or built.time_varying
        if overlay in ("mst", "mbst"):
            assert len(edges) == 2 * (n - 1) and nx.is_tree(nx.Graph(list(edges)))
        if overlay == "complete":
            np.testing.assert_allclose(matrix, np.full((n, n), 1.0 / n))
        if not built.time_varying:
            assert np.all(np.diag(matrix) > 0) and np.all(matrix >= 0)
            assert np.array_equal(built.consensus_matrix(0), built.consensus_matrix(3))


def test_matcha_schedule_is_shared_and_unbiased():
    built = build_overlay("geantdistance", "matcha", MARFOQ_DELAY, seed=3)
    again = build_overlay("geantdistance", "matcha", MARFOQ_DELAY, seed=3)
    other = build_overlay("geantdistance", "matcha", MARFOQ_DELAY, seed=4)
    assert built.time_varying and not build_overlay("gaia", "ring").time_varying
    schedule = built.schedule
    assert np.sum(schedule.activation_probabilities) <= 0.5 * len(schedule.matchings) + 1e-6
    # every silo computes A(k) on its own: a fresh schedule object gives the same matrices
    from fedcdl.topologies.overlays import MatchaSchedule
    fresh = MatchaSchedule(num_silos=schedule.num_silos, matchings=schedule.matchings,
                           activation_probabilities=schedule.activation_probabilities.copy(),
                           alpha=schedule.alpha, rho=schedule.rho, seed=3)
    for k in range(20):
        np.testing.assert_array_equal(built.consensus_matrix(k), fresh.matrix(k))
        np.testing.assert_array_equal(built.consensus_matrix(k), again.consensus_matrix(k))
    assert any(not np.array_equal(built.consensus_matrix(k), other.consensus_matrix(k)) for k in range(20))
    assert len({built.consensus_matrix(k).tobytes() for k in range(20)}) > 1
    mean = np.mean([built.consensus_matrix(k) for k in range(3000)], axis=0)
    np.testing.assert_allclose(mean, built.expected_matrix(), atol=0.03)
    assert build_overlay("gaia", "matcha", MARFOQ_DELAY).cycle_time_ms > MARFOQ_DELAY.compute_ms


def test_edge_colourings_are_proper():
    rng = np.random.default_rng(1)
    for trial in range(30):
        graph = nx.gnp_random_graph(int(rng.integers(3, 25)), float(rng.uniform(0.1, 0.9)), seed=trial)
        edges = list(graph.edges)
        if not edges:
            continue
        colours = misra_gries_colouring(graph.number_of_nodes(), edges)
        max_degree = max(d for _, d in graph.degree)
        assert max(colours) <= max_degree  # at most max-degree + 1 colours (0-based)
        for c in set(colours):
            ends = [x for edge, ce in zip(edges, colours) if ce == c for x in edge]
            assert len(ends) == len(set(ends))
    for n in (2, 5, 8, 11):
        rounds = round_robin_matchings(n)
        assert len(rounds) == (n - 1 if n % 2 == 0 else n)
        assert sorted(e for r in rounds for e in r) == sorted(itertools.combinations(range(n), 2))
        assert all(len({x for e in r for x in e}) == 2 * len(r) for r in rounds)
    assert len(matchings_of(6, list(itertools.combinations(range(6), 2)))) == 5


def test_cube_path_is_hamiltonian_in_the_tree_cube():
    for seed in range(30):
        n = 2 + seed
        tree = nx.random_labeled_tree(n, seed=seed) if hasattr(nx, "random_labeled_tree") else nx.random_tree(n, seed=seed)
        path = cube_hamiltonian_path(list(tree.edges), n)
        assert sorted(path) == list(range(n))
        distance = dict(nx.all_pairs_shortest_path_length(tree))
        assert all(distance[a][b] <= 3 for a, b in zip(path, path[1:]))


def test_bad_overlay_arguments():
    with pytest.raises(ValueError, match="unknown overlay 'hypercube'"):
        build_overlay("gaia", "hypercube")
    assert build_overlay("gaia", "delta_mbst", MARFOQ_DELAY) is build_overlay("gaia", "mbst", MARFOQ_DELAY)
    with pytest.raises(ValueError, match="matcha_budget"):
        build_overlay("gaia", "matcha", matcha_budget=0.0)
    with pytest.raises(ValueError, match="seed"):
        build_overlay("gaia", "matcha", seed=-1)
    ring = build_overlay("gaia", "ring")
    with pytest.raises(ValueError, match="round_k"):
        ring.consensus_matrix(-1)
    with pytest.raises(ValueError, match="silo 11"):
        ring.in_neighbours(11)
    data = json.loads(json.dumps(ring.to_json()))
    assert {"network", "overlay", "silos", "edges", "mixing_matrix", "spectral_gap", "cycle_time_ms"} <= data.keys()
    assert data["silos"] == 11 and len(data["edges"]) == 11 and np.array(data["mixing_matrix"]).shape == (11, 11)


# ------------------------------------------------------------------ CLI


def test_cli_show_table_and_plot(tmp_path):
    from typer.testing import CliRunner

    from fedcdl.cli.app import app

    runner = CliRunner()
    result = runner.invoke(app, ["topology", "show", "gaia", "--overlay", "mst", "--model-bits", "44961717",
                                 "--compute-ms", "25.4", "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.output)
    assert data["network"] == "gaia" and data["overlay"] == "mst" and data["cycle_time_ms"] == pytest.approx(138.1, abs=0.1)
    result = runner.invoke(app, ["topology", "show", "nws", "-o", "matcha", "--access-bps", "1e9"])
    assert result.exit_code == 0, result.output
    assert "cycle time" in result.output and "amazon_us / matcha" in result.output
    result = runner.invoke(app, ["topology", "show", "gaia", "-o", "hypercube"])
    assert result.exit_code == 2 and "unknown overlay" in result.output
    result = runner.invoke(app, ["topology", "show", "gaia", "-o", "ring", "--core-bps", "-1"])
    assert result.exit_code == 2 and "core_bps" in result.output
    png = tmp_path / "sub" / "ring.png"
    result = runner.invoke(app, ["topology", "show", "geantdistance", "-o", "ring", "--plot", str(png)])
    assert result.exit_code == 0, result.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and not list(png.parent.glob("*.tmp"))
    result = runner.invoke(app, ["topology", "table", "--json", "--model-bits", "44961717", "--compute-ms", "25.4"])
    assert result.exit_code == 0, result.output
    table = json.loads(result.output)["cycle_time_ms"]
    assert set(table) == set(NETWORKS) and all(set(row) == set(OVERLAYS) for row in table.values())
    assert table["exodus"]["star"] == pytest.approx(911.9, abs=0.1)
    result = runner.invoke(app, ["topology", "table", "--model-bits", "44961717", "--compute-ms", "25.4"])
    assert result.exit_code == 0 and "geantdistance (40)" in result.output and "911.9" in result.output


def test_cli_import_is_light():
    code = "import sys, cli.app; print('topologies' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True)
    assert out.stdout.strip() == "False"


# ------------------------------------------------------------------ consensus matrices are validated


def _ring_matrix(n: int = 4) -> tuple[np.ndarray, list[tuple[int, int]]]:
    edges = [(k, (k + 1) % n) for k in range(n)]
    matrix = 0.5 * np.eye(n)
    for j, i in edges:
        matrix[i, j] += 0.5
    return matrix, edges


def test_validate_consensus_rejects_each_kind_of_bad_matrix():
    from fedcdl.topologies.overlays import validate_consensus

    def check(matrix, edges, match, doubly=True, positive=True):
        with pytest.raises(ValueError, match=match):
            validate_consensus(matrix, edges, doubly_stochastic=doubly, positive_diagonal=positive, what="t")

    good, edges = _ring_matrix()
    validate_consensus(good, edges, doubly_stochastic=True, positive_diagonal=True, what="t")
    check(good[:3], edges, "finite square")
    check(np.where(np.eye(4, dtype=bool), np.nan, good), edges, "finite square")
    rows = good.copy(); rows[0, 0] += 0.1
    check(rows, edges, "rows do not sum to 1")
    cols = good.copy(); cols[0] = [0.25, 0.0, 0.0, 0.75]  # row 0 still sums to 1; column 0 does not
    check(cols, edges, "not doubly stochastic")
    validate_consensus(cols, edges, doubly_stochastic=False, positive_diagonal=True, what="t")  # row-stochastic only
    extra = good.copy(); extra[0, 2], extra[0, 0] = 0.25, 0.25  # an edge 2 -> 0 the overlay lacks
    check(extra, edges, "support differs", doubly=False)
    check(good, edges[:-1], "support differs")  # an overlay edge with no weight
    no_self = good.copy(); no_self[1] = [0.0, 0.0, 0.0, 0.0]; no_self[1, 0] = 1.0
    check(no_self, edges, "non-positive self weight", doubly=False)
    validate_consensus(no_self, edges, doubly_stochastic=False, positive_diagonal=False, what="t")
    negative = good.copy(); negative[1, 0], negative[1, 1] = -0.5, 1.5
    check(negative, edges, "negative neighbour weight", doubly=False, positive=False)


def test_an_overlay_whose_matrix_fails_validation_is_not_built(monkeypatch):
    """docs/TOPOLOGIES.md: each consensus matrix is "validated when built": a broken Metropolis-Hastings
    matrix stops build_overlay (a delay model of its own, so no cached overlay is returned)."""
    import dataclasses

    import fedcdl.topologies.overlays as overlays

    real = overlays.metropolis_hastings_matrix
    monkeypatch.setattr(overlays, "metropolis_hastings_matrix", lambda n, edges: real(n, edges) * 1.01)
    delay = dataclasses.replace(MARFOQ_DELAY, compute_ms=MARFOQ_DELAY.compute_ms + 0.125)
    for overlay in ("mst", "mbst", "complete"):
        with pytest.raises(ValueError, match="consensus matrix rows do not sum to 1"):
            build_overlay("gaia", overlay, delay)
    build_overlay("gaia", "ring", delay)  # (I + P) / 2 does not use it


# ---------------------------------------------------------- docs/TOPOLOGIES.md's numbers

# docs/TOPOLOGIES.md's first `fedcdl topology table` (defaults: DroNet backbone 10,091,552 bits, T_c 300 ms,
# access 1e10, core 1e9) and Marfoq et al.'s setting; columns in OVERLAYS order.
README_TABLES = {
    (): {
        "gaia": (595.7, 357.8, 377.8, 377.8, 467.1, 467.1, 471.6),
        "amazon_us": (416.3, 320.4, 329.4, 329.4, 358.9, 358.9, 372.0),
        "geantdistance": (490.6, 329.2, 340.7, 340.7, 346.7, 439.3, 443.8),
        "exodus": (642.5, 325.9, 385.1, 385.1, 385.3, 553.5, 554.5),
        "ebone": (576.5, 319.9, 361.6, 361.6, 363.8, 454.9, 455.8),
    },
    ("--model-bits", "44961717", "--compute-ms", "25.4"): {
        "gaia": (390.9, 118.1, 138.1, 138.1, 227.4, 227.4, 231.9),
        "amazon_us": (288.1, 80.7, 89.7, 89.7, 123.2, 123.2, 170.6),
        "geantdistance": (622.3, 102.3, 101.0, 101.0, 107.0, 451.8, 460.3),
        "exodus": (911.9, 96.7, 145.3, 145.3, 145.5, 592.3, 593.7),
        "ebone": (901.7, 89.1, 121.8, 121.8, 124.1, 579.5, 591.7),
    },
}


@pytest.mark.parametrize("args", list(README_TABLES), ids=["defaults", "marfoq"])
def test_topology_table_prints_the_readme_tables_every_column(args):
    from typer.testing import CliRunner

    from fedcdl.cli.app import app

    assert OVERLAYS == ("star", "ring", "mst", "mbst", "matcha", "matcha_plus", "complete")
    result = CliRunner().invoke(app, ["topology", "table", "--json", *args])
    assert result.exit_code == 0, result.output
    table = json.loads(result.output)["cycle_time_ms"]
    for network, published in README_TABLES[args].items():
        got = tuple(round(table[network][name], 1) for name in OVERLAYS)
        assert got == published, network
    result = CliRunner().invoke(app, ["topology", "table", *args])
    assert result.exit_code == 0, result.output
    for network, published in README_TABLES[args].items():
        line = next(line for line in result.output.splitlines() if line.strip().startswith(f"{network} ("))
        assert line.split()[2:] == [f"{v:.1f}" for v in published], line


def test_the_committed_data_files_match_the_reference_gml_files(capsys):
    """docs/TOPOLOGIES.md: the data files are generated from Marfoq et al.'s GML files by
    `python -m fedcdl.topologies.tools_build_data`, and a test compares them with the reference
    files (copied unchanged; see tests/topologies/reference/SOURCES.md)."""
    from fedcdl.topologies.tools_build_data import check_data, data_digest, data_for, main

    reference = Path(__file__).resolve().parent / "reference"
    assert check_data(reference) == []
    assert main([str(reference), "--check"]) == 0
    for name in NETWORKS:
        assert data_digest(data_for(reference, name)) == DATA_INVARIANTS[name][3], name
