"""MATCHA (Wang et al., 2019): matching decomposition, activation probabilities, mixing weight.

The base graph is split into matchings (a proper edge colouring, Misra & Gries, at most
max-degree + 1 colours). Each round every matching j is switched on independently with
probability p_j; A(k) = I - alpha * L(k), L(k) the Laplacian of the switched-on matchings.
p maximises the algebraic connectivity of the expected Laplacian under the communication budget
sum_j p_j <= budget * (number of matchings) (MATCHA eq. 5); alpha minimises the spectral norm
of E[A^T A] - J/N (MATCHA eqs. 6-7, with beta = alpha^2). Marfoq et al. solve both with an SDP
solver; here the first is projected supergradient ascent on lambda_2 and the second a bounded
scalar minimisation of a convex function, both deterministic.
"""

from __future__ import annotations

import numpy as np


def misra_gries_colouring(num_nodes: int, edges: list[tuple[int, int]]) -> list[int]:
    """A proper edge colouring with at most max-degree + 1 colours (Misra & Gries 1992).

    Returns one colour per edge, aligned with `edges`. Colour classes are matchings.
    """
    degree = np.zeros(num_nodes, dtype=np.int64)
    for u, v in edges:
        degree[u] += 1
        degree[v] += 1
    num_colours = int(degree.max(initial=0)) + 1
    # at[x][c] = the neighbour joined to x by an edge of colour c
    at: list[dict[int, int]] = [dict() for _ in range(num_nodes)]
    colour: dict[frozenset, int] = {}
    neighbours: list[list[int]] = [[] for _ in range(num_nodes)]
    for u, v in edges:
        neighbours[u].append(v)
        neighbours[v].append(u)

    def free(x: int, c: int) -> bool:
        return c not in at[x]

    def first_free(x: int) -> int:
        return next(c for c in range(num_colours) if c not in at[x])

    def set_colour(x: int, y: int, c: int | None) -> None:
        old = colour.pop(frozenset((x, y)), None)
        if old is not None:
            del at[x][old]
            del at[y][old]
        if c is not None:
            colour[frozenset((x, y))] = c
            at[x][c] = y
            at[y][c] = x

    for u, v in edges:
        if frozenset((u, v)) in colour:
            continue
        # maximal fan of u starting at v
        fan = [v]
        in_fan = {v}
        extended = True
        while extended:
            extended = False
            for w in neighbours[u]:
                c_w = colour.get(frozenset((u, w)))
                if w not in in_fan and c_w is not None and free(fan[-1], c_w):
                    fan.append(w)
                    in_fan.add(w)
                    extended = True
                    break
        c = first_free(u)
        d = first_free(fan[-1])
        # invert the cd-path from u (it starts with colour d, since c is free on u)
        path_edges = []
        x, want, previous = u, d, None
        while want in at[x] and at[x][want] != previous:
            y = at[x][want]
            path_edges.append((x, y, want))
            previous, x = x, y
            want = c if want == d else d
            if len(path_edges) > len(edges):
                raise RuntimeError("misra_gries_colouring: cd-path did not terminate")
        for x, y, _ in path_edges:
            set_colour(x, y, None)
        for x, y, c_xy in path_edges:
            set_colour(x, y, c if c_xy == d else d)
        # first fan vertex w with d free on w: the prefix up to w is still a fan
        end = next(i for i, w in enumerate(fan) if free(w, d))
        for i in range(end):
            next_colour = colour[frozenset((u, fan[i + 1]))]
            set_colour(u, fan[i + 1], None)
            set_colour(u, fan[i], next_colour)
        set_colour(u, fan[end], d)
    return [colour[frozenset((u, v))] for u, v in edges]


def round_robin_matchings(num_nodes: int) -> list[list[tuple[int, int]]]:
    """The complete graph's edges as N-1 perfect matchings (N even) or N matchings (N odd), by
    the circle method of round-robin tournaments: an optimal edge colouring."""
    players = list(range(num_nodes)) + ([-1] if num_nodes % 2 else [])
    size = len(players)
    rounds = []
    for _ in range(size - 1):
        pairs = [(players[k], players[size - 1 - k]) for k in range(size // 2)]
        rounds.append(sorted((min(a, b), max(a, b)) for a, b in pairs if a >= 0 and b >= 0))
        players = [players[0], players[-1]] + players[1:-1]
    return rounds


def matchings_of(num_nodes: int, edges: list[tuple[int, int]]) -> list[list[tuple[int, int]]]:
    """The base graph's edges split into matchings (colour classes), empty classes dropped:
    round-robin for a complete graph, Misra & Gries otherwise."""
    undirected = {(min(u, v), max(u, v)) for u, v in edges}
    if len(undirected) == num_nodes * (num_nodes - 1) // 2:
        return round_robin_matchings(num_nodes)
    colours = misra_gries_colouring(num_nodes, edges)
    classes: dict[int, list[tuple[int, int]]] = {}
    for edge, c in zip(edges, colours):
        classes.setdefault(c, []).append((min(edge), max(edge)))
    return [classes[c] for c in sorted(classes)]


def laplacian(num_nodes: int, edges: list[tuple[int, int]], weights: np.ndarray | None = None) -> np.ndarray:
    """Weighted graph Laplacian of undirected `edges`."""
    lap = np.zeros((num_nodes, num_nodes))
    if not edges:
        return lap
    idx = np.asarray(edges, dtype=np.int64)
    w = np.ones(len(edges)) if weights is None else np.asarray(weights, dtype=np.float64)
    np.add.at(lap, (idx[:, 0], idx[:, 1]), -w)
    np.add.at(lap, (idx[:, 1], idx[:, 0]), -w)
    np.add.at(lap, (idx[:, 0], idx[:, 0]), w)
    np.add.at(lap, (idx[:, 1], idx[:, 1]), w)
    return lap


def _project_budget(p: np.ndarray, total: float) -> np.ndarray:
    """Euclidean projection onto {0 <= p <= 1, sum p <= total}."""
    clipped = np.clip(p, 0.0, 1.0)
    if clipped.sum() <= total:
        return clipped
    low, high = 0.0, float(np.max(p))
    for _ in range(100):
        shift = 0.5 * (low + high)
        if np.clip(p - shift, 0.0, 1.0).sum() > total:
            low = shift
        else:
            high = shift
    return np.clip(p - high, 0.0, 1.0)


def activation_probabilities(num_nodes: int, matchings: list[list[tuple[int, int]]], budget: float,
                             iterations: int = 400) -> np.ndarray:
    """p maximising lambda_2(sum_j p_j L_j) s.t. 0 <= p <= 1, sum p <= budget * len(matchings).

    lambda_2 is concave in p; its supergradient is (v^T L_j v)_j for a unit Fiedler vector v.
    Projected supergradient ascent with diminishing steps; the best iterate is kept.
    """
    m = len(matchings)
    total = budget * m
    if budget >= 1.0:
        return np.ones(m)
    ends = [np.asarray(match, dtype=np.int64) for match in matchings]
    laplacians = np.stack([laplacian(num_nodes, match) for match in matchings])
    p = np.full(m, budget)
    best_p, best_value = p.copy(), -np.inf
    for step in range(iterations):
        values, vectors = np.linalg.eigh(np.tensordot(p, laplacians, axes=1))
        if values[1] > best_value:
            best_value, best_p = values[1], p.copy()
        fiedler = vectors[:, 1]
        gradient = np.array([np.sum((fiedler[e[:, 0]] - fiedler[e[:, 1]]) ** 2) for e in ends])
        norm = np.linalg.norm(gradient)
        if norm == 0:
            break
        p = _project_budget(p + (0.5 / np.sqrt(step + 1)) * gradient / norm, total)
    return best_p


def mixing_weight(num_nodes: int, matchings: list[list[tuple[int, int]]], p: np.ndarray) -> tuple[float, float]:
    """alpha minimising rho(alpha) = ||I - 2 alpha Lbar + alpha^2 (Lbar^2 + 2 Ltilde) - J/N||_2
    (MATCHA eqs. 6-7 with beta = alpha^2), and that rho. rho is convex in alpha."""
    laplacians = [laplacian(num_nodes, match) for match in matchings]
    mean_laplacian = sum(pj * lap for pj, lap in zip(p, laplacians))
    spread = sum(pj * (1 - pj) * lap for pj, lap in zip(p, laplacians))
    second = mean_laplacian @ mean_laplacian + 2 * spread
    centre = np.eye(num_nodes) - np.ones((num_nodes, num_nodes)) / num_nodes

    def rho(alpha: float) -> float:
        matrix = centre - 2 * alpha * mean_laplacian + alpha ** 2 * second
        return float(np.max(np.abs(np.linalg.eigvalsh(matrix))))

    largest = float(np.max(np.linalg.eigvalsh(mean_laplacian)))
    if largest <= 0:
        return 0.0, rho(0.0)
    from scipy.optimize import minimize_scalar  # here, not at import: it costs every process ~0.7 s of CPU

    result = minimize_scalar(rho, bounds=(0.0, 2.0 / largest), method="bounded", options={"xatol": 1e-10})
    return float(result.x), float(result.fun)
