"""Overlays: which silos exchange models, their consensus matrices and their cycle times.

`build_overlay(network, name, delay)` follows Marfoq et al. (NeurIPS 2020), see docs/DESIGN.md
"Topologies, delay model and cycle time". The DFL update is theta_i <- sum_j A_ij theta_j, so row i of A
holds the weights of i's in-neighbours.

Consensus rules:
- ring: A = (I + P) / 2, silo i keeping half of its own model and taking half of its
  predecessor's on the directed tour (doubly stochastic: P is a permutation).
- mst, mbst, complete: Metropolis-Hastings weights A_ij = 1 / (1 + max(deg_i, deg_j)) on
  overlay edges, A_ii = 1 - sum_j A_ij: symmetric, doubly stochastic, non-negative, positive
  diagonal, and computable by each silo from its neighbours' degrees alone. On the complete
  overlay it is exactly J / N.
- star: the effective matrix of one SFL round, J / N (the server averages every silo and
  sends the mean back; the coordinator's FedAvg weights by sample count, J / N is the
  equal-count case). Its support is the star's two-hop closure, i.e. every pair.
- matcha, matcha_plus: A(k) = I - alpha L(k) from the matchings switched on in round k, drawn
  from (seed, k) so every silo computes the same matrix without coordination; symmetric and
  doubly stochastic (its diagonal may be negative for large alpha, as in MATCHA).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import networkx as nx
import numpy as np

from fedcdl.topologies.delay import DelayModel, cycle_time_of_edges, edge_delays_ms
from fedcdl.topologies.matcha import activation_probabilities, laplacian, matchings_of, mixing_weight
from fedcdl.topologies.spanning import (christofides_tour, cube_hamiltonian_path, kruskal_tree, prim_tree, tour_length,
                                 two_opt)
from fedcdl.topologies.underlay import Underlay, load_underlay

OVERLAYS: tuple[str, ...] = ("star", "ring", "mst", "mbst", "matcha", "matcha_plus", "complete")
"""The communication overlays (the paper's cycle-time table has one column each)."""

ISOLATED = "isolated"
"""The overlay without edges (every silo alone: the local-only floor); `build_overlay` accepts
it beside OVERLAYS."""

OVERLAY_ALIASES: dict[str, str] = {"delta_mbst": "mbst", "delta-mbst": "mbst", "matcha+": "matcha_plus",
                                   "matcha-plus": "matcha_plus", "server": "star", "centralized": "star",
                                   "local": "isolated", "none": "isolated"}

MATCHA_SIMULATED_ROUNDS = 1000
"""Rounds sampled to estimate MATCHA's mean cycle time (as Marfoq et al.)."""

MATCHA_CYCLE_TIME_SEED = 0
"""Seed of those sampled rounds, fixed so the reported cycle time does not depend on the run."""

_ATOL = 1e-9


def resolve_overlay_name(overlay: str) -> str:
    """The canonical overlay name, or ValueError listing the valid ones."""
    key = overlay.strip().lower()
    key = OVERLAY_ALIASES.get(key, key)
    if key not in OVERLAYS and key != ISOLATED:
        raise ValueError(f"unknown overlay {overlay!r}: choose one of {', '.join(OVERLAYS + (ISOLATED,))}")
    return key


def metropolis_hastings_matrix(num_silos: int, undirected_edges: list[tuple[int, int]]) -> np.ndarray:
    """A_ij = 1 / (1 + max(deg_i, deg_j)) on edges, A_ii = 1 - sum_j A_ij."""
    degree = np.zeros(num_silos, dtype=np.int64)
    for u, v in undirected_edges:
        degree[u] += 1
        degree[v] += 1
    matrix = np.zeros((num_silos, num_silos))
    for u, v in undirected_edges:
        matrix[u, v] = matrix[v, u] = 1.0 / (1.0 + max(degree[u], degree[v]))
    np.fill_diagonal(matrix, 1.0 - matrix.sum(axis=1))
    return matrix


def validate_consensus(matrix: np.ndarray, edges: list[tuple[int, int]], *, doubly_stochastic: bool,
                       positive_diagonal: bool, what: str) -> None:
    """Raise ValueError unless rows sum to 1, off-diagonal support is exactly `edges` (j -> i
    listed as (j, i) means A_ij > 0), the diagonal is positive where promised, and columns sum to
    1 where doubly stochastic is promised."""
    n = matrix.shape[0]
    if matrix.shape != (n, n) or not np.all(np.isfinite(matrix)):
        raise ValueError(f"{what}: consensus matrix must be a finite square array, got shape {matrix.shape}")
    if not np.allclose(matrix.sum(axis=1), 1.0, atol=_ATOL):
        raise ValueError(f"{what}: consensus matrix rows do not sum to 1")
    if doubly_stochastic and not np.allclose(matrix.sum(axis=0), 1.0, atol=_ATOL):
        raise ValueError(f"{what}: consensus matrix is not doubly stochastic")
    expected = np.zeros((n, n), dtype=bool)
    for j, i in edges:
        expected[i, j] = True
    support = np.abs(matrix) > _ATOL
    np.fill_diagonal(support, False)
    if not np.array_equal(support, expected):
        raise ValueError(f"{what}: consensus matrix support differs from the overlay's edges")
    if positive_diagonal and not np.all(np.diag(matrix) > _ATOL):
        raise ValueError(f"{what}: consensus matrix has a non-positive self weight")
    if np.any(matrix[expected] < -_ATOL):
        raise ValueError(f"{what}: consensus matrix has a negative neighbour weight")


def spectral_gap(matrix: np.ndarray) -> float:
    """1 - (second largest eigenvalue modulus): how fast repeated mixing reaches consensus."""
    if np.allclose(matrix, matrix.T, atol=_ATOL):
        moduli = np.sort(np.abs(np.linalg.eigvalsh(matrix)))[::-1]
    else:
        moduli = np.sort(np.abs(np.linalg.eigvals(matrix)))[::-1]
    return float(1.0 - moduli[1]) if len(moduli) > 1 else 1.0


@dataclass(frozen=True, eq=False)
class MatchaSchedule:
    """MATCHA's random schedule: matchings, activation probabilities, alpha and the shared seed."""

    num_silos: int
    matchings: tuple[tuple[tuple[int, int], ...], ...]
    activation_probabilities: np.ndarray
    alpha: float
    rho: float
    seed: int

    def activations(self, round_k: int) -> np.ndarray:
        """Which matchings are on in round k: independent Bernoulli(p_j) from (seed, k), redrawn
        while none is on (as Marfoq et al.); every silo computes the same draw."""
        rng = np.random.default_rng([self.seed, round_k])
        if not np.any(self.activation_probabilities > 0):
            return np.zeros(len(self.matchings), dtype=bool)
        while True:
            on = rng.random(len(self.matchings)) < self.activation_probabilities
            if on.any():
                return on

    def active_edges(self, round_k: int) -> list[tuple[int, int]]:
        on = self.activations(round_k)
        return [edge for j, match in enumerate(self.matchings) if on[j] for edge in match]

    def matrix(self, round_k: int) -> np.ndarray:
        """A(k) = I - alpha L(k)."""
        return np.eye(self.num_silos) - self.alpha * laplacian(self.num_silos, self.active_edges(round_k))

    def expected_matrix(self) -> np.ndarray:
        """E[A(k)] = I - alpha E[L(k)], E[L] = sum_j p_j L_j / P(some matching on) (the redraw)."""
        p = self.activation_probabilities
        none_on = float(np.prod(1.0 - p))
        mean = sum(pj * laplacian(self.num_silos, list(match)) for pj, match in zip(p, self.matchings))
        return np.eye(self.num_silos) - self.alpha * mean / max(1.0 - none_on, 1e-300)


class Overlay:
    """A communication overlay on an underlay: directed edges, consensus matrix per round and the
    simulated cycle time under a delay model. Built by `build_overlay`; treat as read-only."""

    def __init__(self, *, underlay: Underlay, name: str, edges: list[tuple[int, int]], delay: DelayModel,
                 cycle_time_ms: float, static_matrix: np.ndarray | None = None,
                 schedule: MatchaSchedule | None = None, server: int | None = None) -> None:
        self.underlay = underlay
        self.network = underlay.name
        self.name = name
        self.num_silos = underlay.num_silos
        self.edges = sorted(set(edges))
        self.delay = delay
        self.cycle_time_ms = float(cycle_time_ms)
        self.server = server
        self.schedule = schedule
        self.time_varying = schedule is not None
        self._static_matrix = static_matrix
        if static_matrix is not None:
            static_matrix.setflags(write=False)
        self._expected = static_matrix if schedule is None else schedule.expected_matrix()
        self.spectral_gap = spectral_gap(self._expected)
        self._transit: dict[tuple[int, int], float] | None = None
        self._recent: dict[int, np.ndarray] = {}  # round -> validated, read-only A(k) (time-varying)

    def __repr__(self) -> str:
        return (f"Overlay(network={self.network!r}, name={self.name!r}, silos={self.num_silos}, "
                f"edges={len(self.edges)}, cycle_time_ms={self.cycle_time_ms:.1f})")

    def consensus_matrix(self, round_k: int = 0) -> np.ndarray:
        """A(k), (N, N) float64, rows sum to 1; the same every round for static overlays."""
        return np.array(self._matrix_of(round_k))

    def _matrix_of(self, round_k: int) -> np.ndarray:
        """A(k), read-only: drawn and validated once per round for a time-varying overlay (a
        silo asks for it, its in- and its out-neighbours each round; the last 8 rounds kept)."""
        if isinstance(round_k, bool) or not isinstance(round_k, (int, np.integer)) or round_k < 0:
            raise ValueError(f"round_k must be a non-negative integer, got {round_k!r}")
        if self.schedule is None:
            return self._static_matrix
        round_k = int(round_k)
        matrix = self._recent.get(round_k)
        if matrix is None:
            matrix = self.schedule.matrix(round_k)
            active = self.schedule.active_edges(round_k)
            validate_consensus(matrix, active + [(v, u) for u, v in active], doubly_stochastic=True,
                               positive_diagonal=False, what=f"{self.network}/{self.name} round {round_k}")
            matrix.setflags(write=False)
            if len(self._recent) >= 8:
                self._recent.pop(next(iter(self._recent)))
            self._recent[round_k] = matrix
        return matrix

    def expected_matrix(self) -> np.ndarray:
        """E[A(k)]: A itself for static overlays."""
        return np.array(self._expected)

    def in_neighbours(self, i: int, round_k: int = 0) -> list[int]:
        """Silos j != i whose model i mixes in round k (A_ij > 0), sorted."""
        row = self._matrix_of(round_k)[self._silo(i)]
        return [int(j) for j in np.flatnonzero(row > _ATOL) if j != i]

    def out_neighbours(self, i: int, round_k: int = 0) -> list[int]:
        """Silos j != i that mix i's model in round k (A_ji > 0), sorted."""
        column = self._matrix_of(round_k)[:, self._silo(i)]
        return [int(j) for j in np.flatnonzero(column > _ATOL) if j != i]

    def transit_ms(self, sender: int, receiver: int) -> float:
        """Communication part of the edge delay sender -> receiver (d_ij - T_c): latency plus
        the slowest of the degree-scaled access transfers and the path transfer. Used to hold
        messages until their delay-model arrival time when a run emulates the WAN."""
        if self._transit is None:
            edges = np.asarray(self.edges, dtype=np.int64).reshape(-1, 2)
            connectivity = self.underlay.connectivity
            transfer = self.delay.transfer_ms(connectivity.bandwidth_bps(self.delay.core_bps))
            delays = edge_delays_ms(edges, connectivity.latency_ms[edges[:, 0], edges[:, 1]],
                                    transfer[edges[:, 0], edges[:, 1]], self.delay, self.num_silos)
            self._transit = {(int(u), int(v)): float(d) - self.delay.compute_ms for (u, v), d in zip(edges, delays)}
        key = (self._silo(sender), self._silo(receiver))
        if key not in self._transit:
            raise ValueError(f"{self.network}/{self.name}: no overlay edge {key[0]} -> {key[1]}")
        return self._transit[key]

    def _silo(self, i: int) -> int:
        if not (0 <= int(i) < self.num_silos):
            raise ValueError(f"silo {i!r} outside 0..{self.num_silos - 1} of {self.network}")
        return int(i)

    def to_json(self) -> dict:
        """A JSON-ready description (mixing_matrix is E[A] for MATCHA)."""
        data = {
            "network": self.network,
            "overlay": self.name,
            "silos": self.num_silos,
            "node_names": list(self.underlay.node_names),
            "edges": [[int(u), int(v)] for u, v in self.edges],
            "time_varying": self.time_varying,
            "server": self.server,
            "mixing_matrix": self._expected.tolist(),
            "spectral_gap": self.spectral_gap,
            "cycle_time_ms": self.cycle_time_ms,
            "delay": self.delay.to_json(),
        }
        if self.schedule is not None:
            data["matcha"] = {
                "matchings": [[list(edge) for edge in match] for match in self.schedule.matchings],
                "activation_probabilities": self.schedule.activation_probabilities.tolist(),
                "alpha": self.schedule.alpha,
                "rho": self.schedule.rho,
                "seed": self.schedule.seed,
                "simulated_rounds": MATCHA_SIMULATED_ROUNDS,
            }
        return data


# ---------------------------------------------------------------- builders


class _Pairs:
    """Per-pair quantities of the connectivity graph under one delay model, as (N, N) arrays."""

    def __init__(self, underlay: Underlay, delay: DelayModel) -> None:
        connectivity = underlay.connectivity
        self.n = underlay.num_silos
        self.latency_ms = connectivity.latency_ms
        self.bandwidth_bps = connectivity.bandwidth_bps(delay.core_bps)
        with np.errstate(divide="ignore"):
            self.transfer_ms = delay.transfer_ms(self.bandwidth_bps)
        np.fill_diagonal(self.transfer_ms, 0.0)
        # Marfoq et al.'s edge order of the connectivity graph: from each silo, the others it
        # reaches in Dijkstra order, each pair once (it fixes Kruskal's tie-breaking).
        seen: set[tuple[int, int]] = set()
        self.pair_order: list[tuple[int, int]] = []
        for i, order in enumerate(connectivity.discovery_order):
            for j in order:
                if j != i and (min(i, j), max(i, j)) not in seen:
                    seen.add((min(i, j), max(i, j)))
                    self.pair_order.append((i, j))
        self.delay = delay

    def delays(self, edges: list[tuple[int, int]]) -> np.ndarray:
        index = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        return edge_delays_ms(index, self.latency_ms[index[:, 0], index[:, 1]],
                              self.transfer_ms[index[:, 0], index[:, 1]], self.delay, self.n)

    def cycle_time(self, edges: list[tuple[int, int]]) -> float:
        return cycle_time_of_edges(edges, self.delays(edges), self.n)


def _both_ways(undirected: list[tuple[int, int]]) -> list[tuple[int, int]]:
    return [(u, v) for u, v in undirected] + [(v, u) for u, v in undirected]


def _checked(matrix: np.ndarray, edges: list[tuple[int, int]], what: str, *, positive_diagonal: bool = True,
             support: list[tuple[int, int]] | None = None) -> np.ndarray:
    validate_consensus(matrix, edges if support is None else support, doubly_stochastic=True,
                       positive_diagonal=positive_diagonal, what=what)
    return matrix


def _star(underlay: Underlay, pairs: _Pairs) -> Overlay:
    """Server at the node of highest load centrality (by latency) of the connectivity graph; each
    spoke follows the Dijkstra path by T_c + l + M/A, with that path's summed latency and the
    bandwidth of its last hop. Reported cycle time 2 (tau - T_c) + T_c (download then upload)."""
    n, delay = pairs.n, pairs.delay
    graph = nx.Graph()
    graph.add_nodes_from(range(n))
    for i, j in pairs.pair_order:
        graph.add_edge(i, j, latency=float(pairs.latency_ms[i, j]),
                       weight=float(delay.compute_ms + pairs.latency_ms[i, j] + pairs.transfer_ms[i, j]))
    centrality = nx.load_centrality(graph, weight="latency")
    server = max(centrality, key=centrality.get)
    _, paths = nx.single_source_dijkstra(graph, server, weight="weight")
    spokes, latency, transfer = [], [], []
    for node in range(n):
        if node == server:
            continue
        path = paths[node]
        path_latency = sum(pairs.latency_ms[a, b] for a, b in zip(path, path[1:]))
        last_hop_transfer = pairs.transfer_ms[path[-2], path[-1]]
        for edge in ((server, node), (node, server)):
            spokes.append(edge)
            latency.append(path_latency)
            transfer.append(last_hop_transfer)
    delays = edge_delays_ms(np.asarray(spokes), np.asarray(latency), np.asarray(transfer), delay, n)
    tau = cycle_time_of_edges(spokes, delays, n)
    matrix = _checked(np.full((n, n), 1.0 / n), [(i, j) for i in range(n) for j in range(n) if i != j],
                      f"{underlay.name}/star")
    star = Overlay(underlay=underlay, name="star", edges=spokes, delay=delay,
                   cycle_time_ms=2 * (tau - delay.compute_ms) + delay.compute_ms, static_matrix=matrix,
                   server=int(server))
    star._transit = {(int(u), int(v)): float(d) - delay.compute_ms for (u, v), d in zip(spokes, delays)}
    return star


def _ring(underlay: Underlay, pairs: _Pairs) -> Overlay:
    """Christofides tour on w_ij = T_c + l_ij + max(t_up, t_dn, M/A_ij), shortened by 2-opt,
    used as a directed ring; A = (I + P) / 2, each silo receiving from its predecessor."""
    n, delay = pairs.n, pairs.delay
    weights = delay.compute_ms + pairs.latency_ms + np.maximum(max(delay.upload_ms, delay.download_ms),
                                                                pairs.transfer_ms)
    np.fill_diagonal(weights, 0.0)
    tour = christofides_tour(weights)
    improved = two_opt(weights, tour)
    if tour_length(weights, improved) < tour_length(weights, tour):
        tour = improved
    if n == 2:
        edges = [(tour[0], tour[1]), (tour[1], tour[0])]
    else:
        edges = [(tour[k], tour[(k + 1) % n]) for k in range(n)]
    matrix = 0.5 * np.eye(n)
    for u, v in edges:
        matrix[v, u] += 0.5
    matrix = _checked(matrix, edges, f"{underlay.name}/ring")
    return Overlay(underlay=underlay, name="ring", edges=edges, delay=delay,
                   cycle_time_ms=pairs.cycle_time(edges), static_matrix=matrix)


def _tree_overlay(underlay: Underlay, pairs: _Pairs, name: str, tree: list[tuple[int, int]]) -> Overlay:
    edges = _both_ways(tree)
    matrix = _checked(metropolis_hastings_matrix(pairs.n, tree), edges, f"{underlay.name}/{name}")
    return Overlay(underlay=underlay, name=name, edges=edges, delay=pairs.delay,
                   cycle_time_ms=pairs.cycle_time(edges), static_matrix=matrix)


def _mst_weights(pairs: _Pairs) -> np.ndarray:
    return pairs.delay.compute_ms + pairs.latency_ms + pairs.transfer_ms


def _mst(underlay: Underlay, pairs: _Pairs) -> Overlay:
    """Kruskal on T_c + l_ij + M/A_ij (no access term), evaluated with degree-scaled access delays."""
    return _tree_overlay(underlay, pairs, "mst", kruskal_tree(_mst_weights(pairs), pairs.pair_order))


def _mbst(underlay: Underlay, pairs: _Pairs) -> Overlay:
    """delta-MBST: the spanning tree of smallest cycle time among candidates, on the round-trip
    weight T_c + l_ij + max(t_up, t_dn, M/A_ij) + max(t_up, t_dn, M/A_ji): a Hamiltonian path in
    the cube of that weight's MST (a 2-MBST approximation), and delta-Prim trees for delta =
    2..N-1 (stopping once delta no longer binds), then the MST itself, which is also a spanning
    tree. The first smallest wins."""
    n, delay = pairs.n, pairs.delay
    access = max(delay.upload_ms, delay.download_ms)
    one_way = np.maximum(access, pairs.transfer_ms)
    round_trip = delay.compute_ms + pairs.latency_ms + one_way + one_way.T
    np.fill_diagonal(round_trip, 0.0)
    path = cube_hamiltonian_path(kruskal_tree(round_trip, pairs.pair_order), n)
    best_tree = list(zip(path, path[1:]))
    best_time = pairs.cycle_time(_both_ways(best_tree))
    masked = round_trip.copy()
    np.fill_diagonal(masked, np.inf)
    for max_degree in range(2, n):
        tree = prim_tree(masked, max_degree)
        time = pairs.cycle_time(_both_ways(tree))
        if time < best_time:
            best_tree, best_time = tree, time
        degree = np.bincount(np.asarray(tree).ravel(), minlength=n)
        if degree.max() < max_degree:  # the bound no longer binds: larger deltas give this tree
            break
    mst = kruskal_tree(_mst_weights(pairs), pairs.pair_order)
    if pairs.cycle_time(_both_ways(mst)) < best_time:
        best_tree = mst
    return _tree_overlay(underlay, pairs, "mbst", best_tree)


def _complete(underlay: Underlay, pairs: _Pairs) -> Overlay:
    n = pairs.n
    undirected = [(i, j) for i in range(n) for j in range(i + 1, n)]
    return _tree_overlay(underlay, pairs, "complete", undirected)


def _isolated(underlay: Underlay, pairs: _Pairs) -> Overlay:
    """No edges: every silo keeps its own model (A = I), the local-only floor of the tables;
    a round is its compute alone."""
    matrix = _checked(np.eye(pairs.n), [], f"{underlay.name}/isolated")
    return Overlay(underlay=underlay, name="isolated", edges=[], delay=pairs.delay,
                   cycle_time_ms=float(pairs.delay.compute_ms), static_matrix=matrix)


def _matcha(underlay: Underlay, pairs: _Pairs, name: str, seed: int, budget: float) -> Overlay:
    """MATCHA on the underlay's links (matcha) or on the connectivity graph (matcha_plus).

    The overlay's edges are those of the matchings with a positive activation probability.

    Cycle time: the mean, over MATCHA_SIMULATED_ROUNDS rounds drawn from seed
    MATCHA_CYCLE_TIME_SEED, of the slowest directed edge delay of the round's graph (degrees
    counted in that round). Marfoq et al. divide the sum by rounds - 1; this is the plain mean.
    """
    n, delay = pairs.n, pairs.delay
    matchings, p, alpha, rho = _matcha_design(underlay, name, budget)
    schedule = MatchaSchedule(num_silos=n, matchings=tuple(tuple(m) for m in matchings),
                              activation_probabilities=p, alpha=alpha, rho=rho, seed=int(seed))
    # simulated cycle time, vectorised over the base edges
    edge_list = np.asarray([edge for match in matchings for edge in match], dtype=np.int64)
    edge_matching = np.asarray([j for j, match in enumerate(matchings) for _ in match])
    latency = pairs.latency_ms[edge_list[:, 0], edge_list[:, 1]]
    transfer = pairs.transfer_ms[edge_list[:, 0], edge_list[:, 1]]
    timing = MatchaSchedule(num_silos=n, matchings=schedule.matchings, activation_probabilities=p,
                            alpha=alpha, rho=rho, seed=MATCHA_CYCLE_TIME_SEED)
    round_times = np.empty(MATCHA_SIMULATED_ROUNDS)
    for k in range(MATCHA_SIMULATED_ROUNDS):
        on = timing.activations(k)[edge_matching]
        if not on.any():
            round_times[k] = delay.compute_ms
            continue
        active = edge_list[on]
        degree = np.bincount(active.ravel(), minlength=n)
        forward = np.maximum(degree[active[:, 0]] * delay.upload_ms, degree[active[:, 1]] * delay.download_ms)
        backward = np.maximum(degree[active[:, 1]] * delay.upload_ms, degree[active[:, 0]] * delay.download_ms)
        slowest = np.maximum(np.maximum(forward, backward), transfer[on])
        round_times[k] = delay.compute_ms + float(np.max(latency[on] + slowest))
    usable = [edge for j, match in enumerate(matchings) if p[j] > 0 for edge in match]
    expected = schedule.expected_matrix()
    validate_consensus(expected, _both_ways(usable), doubly_stochastic=True, positive_diagonal=False,
                       what=f"{underlay.name}/{name} expected")
    return Overlay(underlay=underlay, name=name, edges=_both_ways(usable), delay=delay,
                   cycle_time_ms=float(round_times.mean()), schedule=schedule)


@functools.lru_cache(maxsize=64)
def _matcha_design(underlay: Underlay, name: str, budget: float):
    """Matchings, activation probabilities, alpha and rho: they depend on the graph and the
    budget only, not on the delay model, so they are computed once per (network, budget)."""
    n = underlay.num_silos
    if name == "matcha":
        base = [(min(u, v), max(u, v)) for u, v, _ in underlay.links]
    else:
        base = [(i, j) for i in range(n) for j in range(i + 1, n)]
    matchings = matchings_of(n, base)
    p = activation_probabilities(n, matchings, budget)
    p = np.where(p < 1e-6, 0.0, p)  # a matching that is (almost) never on is not part of the overlay
    alpha, rho = mixing_weight(n, matchings, p)
    return matchings, p, alpha, rho


@functools.lru_cache(maxsize=256)
def _build_cached(underlay: Underlay, overlay: str, delay: DelayModel, seed: int, budget: float) -> Overlay:
    pairs = _Pairs(underlay, delay)
    if overlay == "star":
        return _star(underlay, pairs)
    if overlay == "ring":
        return _ring(underlay, pairs)
    if overlay == "mst":
        return _mst(underlay, pairs)
    if overlay == "mbst":
        return _mbst(underlay, pairs)
    if overlay == "complete":
        return _complete(underlay, pairs)
    if overlay == "isolated":
        return _isolated(underlay, pairs)
    return _matcha(underlay, pairs, overlay, seed, budget)


def build_overlay(network: str | Path | Underlay, overlay: str, delay: DelayModel | None = None, *,
                  seed: int = 0, matcha_budget: float = 0.5) -> Overlay:
    """The overlay `overlay` (one of OVERLAYS) on `network` (a built-in name, a GML path or an
    Underlay) under `delay` (default DelayModel()). `seed` draws MATCHA's rounds; `matcha_budget`
    is MATCHA's communication budget in (0, 1]. Cached per arguments."""
    name = resolve_overlay_name(overlay)
    underlay = load_underlay(network)
    delay = DelayModel() if delay is None else delay
    if not isinstance(delay, DelayModel):
        raise ValueError(f"delay must be a DelayModel, got {type(delay).__name__}")
    if not (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and seed >= 0):
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    budget = float(matcha_budget)
    if not (0.0 < budget <= 1.0):
        raise ValueError(f"matcha_budget must be in (0, 1], got {matcha_budget!r}")
    if name not in ("matcha", "matcha_plus"):
        seed, budget = 0, 0.5  # they do not affect static overlays: share one cache entry
    return _build_cached(underlay, name, delay, int(seed), budget)


def cycle_time_ms(network: str | Path | Underlay, overlay: str, delay: DelayModel | None = None) -> float:
    """Simulated cycle time (ms) of `overlay` on `network` under `delay`."""
    return build_overlay(network, overlay, delay).cycle_time_ms
