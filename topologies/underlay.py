"""Underlay networks: the physical graphs the silos sit on, and the connectivity between silo pairs.

Built-in underlays are the project's own JSON files in `topologies/data/`, written from the GML
files of Marfoq et al. (see `topologies/tools_build_data.py`); any Topology-Zoo-style GML can be
loaded by path. The connectivity between every silo pair follows Marfoq et al.: the shortest
path on the underlay by distance, `latency_ms = 0.0085 * path_km + 4` and available bandwidth
`core_bps / hops`.
"""

from __future__ import annotations

import functools
import json
import math
import re
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import networkx as nx
import numpy as np

NETWORKS: tuple[str, ...] = ("gaia", "amazon_us", "geantdistance", "exodus", "ebone")
"""Built-in underlays, in the order of Marfoq et al.'s tables."""

NETWORK_ALIASES: dict[str, str] = {"nws": "amazon_us"}
"""Other names of built-in underlays (the CDL paper calls amazon_us "NWS")."""

LATENCY_MS_PER_KM = 0.0085
"""Propagation latency per km of shortest path (Marfoq et al.)."""

LATENCY_BASE_MS = 4.0
"""Fixed latency of every silo pair (Marfoq et al.)."""

EARTH_RADIUS_KM = 6371.0088
"""Mean Earth radius, for great-circle distances of GML files that give only latitude/longitude."""


def great_circle_km(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Haversine great-circle distance in km between two points given in degrees."""
    phi1, phi2 = math.radians(lat1), math.radians(lat2)
    dphi, dlmb = phi2 - phi1, math.radians(lon2 - lon1)
    h = math.sin(dphi / 2) ** 2 + math.cos(phi1) * math.cos(phi2) * math.sin(dlmb / 2) ** 2
    return 2 * EARTH_RADIUS_KM * math.asin(min(1.0, math.sqrt(h)))


@dataclass(frozen=True)
class Connectivity:
    """Every silo pair's shortest underlay path (by distance), as dense (N, N) arrays.

    `path_km[i, j]` is the path length, `hops[i, j]` its number of links (0 on the diagonal).
    `discovery_order[i]` lists the silos in the order Dijkstra from i settled them; overlay
    builders use it to enumerate pairs in the same order as Marfoq et al.'s code, so that ties
    between equal weights break the same way.
    """

    path_km: np.ndarray
    hops: np.ndarray
    discovery_order: tuple[tuple[int, ...], ...]

    @property
    def latency_ms(self) -> np.ndarray:
        """latency_ij = 0.0085 ms/km * path_km + 4 ms (diagonal 0)."""
        latency = LATENCY_MS_PER_KM * self.path_km + LATENCY_BASE_MS
        np.fill_diagonal(latency, 0.0)
        return latency

    def bandwidth_bps(self, core_bps: float) -> np.ndarray:
        """Available bandwidth of each pair: the core capacity shared by its hops (diagonal inf)."""
        with np.errstate(divide="ignore"):
            return core_bps / self.hops


@dataclass(frozen=True, eq=False)
class Underlay:
    """A physical network of silos: node i is silo i; edges carry `distance_km`.

    `positions` is an (N, 2) array of (latitude, longitude) in degrees where the data has them,
    else None. `links` lists the edges (u, v, distance_km) in data-file order, the order they were
    added to `graph` (networkx's neighbour order, and so shortest-path tie-breaking, follows it).
    """

    name: str
    node_names: tuple[str, ...]
    graph: nx.Graph
    positions: np.ndarray | None = None
    source: str = ""
    links: tuple[tuple[int, int, float], ...] = ()
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def num_silos(self) -> int:
        return len(self.node_names)

    @property
    def num_links(self) -> int:
        return self.graph.number_of_edges()

    @property
    def connectivity(self) -> Connectivity:
        """All-pairs shortest paths by distance, computed once per underlay."""
        if "connectivity" not in self._cache:
            self._cache["connectivity"] = _shortest_paths(self.graph)
        return self._cache["connectivity"]

    def layout_xy(self) -> np.ndarray:
        """2-D drawing coordinates: (longitude, latitude) where known, else a classical MDS of the
        shortest-path distances (km), so the picture still reflects geography."""
        if self.positions is not None:
            return self.positions[:, ::-1].copy()
        dist = self.connectivity.path_km
        n = len(dist)
        centring = np.eye(n) - np.ones((n, n)) / n
        gram = -0.5 * centring @ (dist ** 2) @ centring
        values, vectors = np.linalg.eigh(gram)
        top = np.argsort(values)[::-1][:2]
        xy = vectors[:, top] * np.sqrt(np.clip(values[top], 0.0, None))
        if not np.any(xy):
            angle = 2 * np.pi * np.arange(n) / n
            xy = np.column_stack([np.cos(angle), np.sin(angle)])
        return xy

    def to_json(self) -> dict:
        """The project's data-file form (see `topologies/data/`)."""
        nodes = []
        for i, name in enumerate(self.node_names):
            node: dict = {"id": i, "name": name}
            if self.positions is not None:
                node["latitude"], node["longitude"] = float(self.positions[i, 0]), float(self.positions[i, 1])
            nodes.append(node)
        edges = [[u, v, distance_km] for u, v, distance_km in self.links]
        return {"name": self.name, "source": self.source, "nodes": nodes, "edges": edges}


def _shortest_paths(graph: nx.Graph) -> Connectivity:
    """Dijkstra by `distance_km` from every silo (networkx, so equal-length paths tie-break as in
    Marfoq et al.'s code, which matters for the hop count and hence the bandwidth)."""
    n = graph.number_of_nodes()
    path_km = np.zeros((n, n))
    hops = np.zeros((n, n), dtype=np.int64)
    order: list[tuple[int, ...]] = []
    for source, paths in nx.all_pairs_dijkstra_path(graph, weight="distance_km"):
        order.append(tuple(paths))
        for target, path in paths.items():
            path_km[source, target] = sum(graph[a][b]["distance_km"] for a, b in zip(path, path[1:]))
            hops[source, target] = len(path) - 1
    return Connectivity(path_km=path_km, hops=hops, discovery_order=tuple(order))


def _build(name: str, node_names: list[str], edges: list[tuple[int, int, float]],
           positions: np.ndarray | None, source: str) -> Underlay:
    """Check and assemble an underlay; edges are added in the given order (it fixes tie-breaking)."""
    n = len(node_names)
    if n < 2:
        raise ValueError(f"underlay {name!r}: needs at least 2 silos, has {n}")
    graph = nx.Graph(name=name)
    graph.add_nodes_from(range(n))
    for u, v, distance_km in edges:
        if not (0 <= u < n and 0 <= v < n):
            raise ValueError(f"underlay {name!r}: edge ({u}, {v}) names a silo outside 0..{n - 1}")
        if u == v:
            continue
        if not (math.isfinite(distance_km) and distance_km >= 0):
            raise ValueError(f"underlay {name!r}: edge ({u}, {v}) has distance {distance_km!r} km; "
                             "needs a finite non-negative number")
        if graph.has_edge(u, v):  # parallel links: keep the shorter one
            graph[u][v]["distance_km"] = min(float(distance_km), graph[u][v]["distance_km"])
        else:
            graph.add_edge(u, v, distance_km=float(distance_km))
    links = tuple((int(u), int(v), float(graph[u][v]["distance_km"]))
                  for u, v in dict.fromkeys((min(a, b), max(a, b)) for a, b, _ in edges if a != b))
    if not nx.is_connected(graph):
        parts = nx.number_connected_components(graph)
        raise ValueError(f"underlay {name!r}: not connected ({parts} components); every silo must reach every other")
    return Underlay(name=name, node_names=tuple(node_names), graph=graph, positions=positions,
                    source=source, links=links)


def underlay_from_json(data: dict) -> Underlay:
    """An underlay from the project's data-file form (the inverse of `Underlay.to_json`)."""
    try:
        nodes = sorted(data["nodes"], key=lambda node: node["id"])
        if [node["id"] for node in nodes] != list(range(len(nodes))):
            raise ValueError("node ids must be 0..N-1")
        names = [str(node["name"]) for node in nodes]
        positions = None
        if nodes and all("latitude" in node and "longitude" in node for node in nodes):
            positions = np.array([[node["latitude"], node["longitude"]] for node in nodes], dtype=np.float64)
        edges = [(int(u), int(v), float(d)) for u, v, d in data["edges"]]
        name = str(data["name"])
    except (KeyError, TypeError) as err:
        raise ValueError(f"underlay data: malformed ({err!r}); needs name, nodes[{{id, name}}], edges[[u, v, km]]") from err
    return _build(name, names, edges, positions, str(data.get("source", "")))


def underlay_from_gml(path: str | Path, name: str | None = None) -> Underlay:
    """Read a Topology-Zoo-style GML: silos in `id` order, names from `label`, edge `distance`
    in km, or the great-circle distance between the nodes' Latitude/Longitude where an edge has
    no `distance`."""
    path = Path(path)
    try:
        raw = nx.read_gml(path, label="id")
    except (OSError, nx.NetworkXError, ValueError, UnicodeDecodeError) as err:
        raise ValueError(f"GML file {str(path)!r}: cannot be read as GML ({err})") from err
    ids = sorted(raw.nodes)
    index = {node_id: i for i, node_id in enumerate(ids)}
    names = [str(raw.nodes[node_id].get("label", node_id)) for node_id in ids]
    has_position = all("Latitude" in raw.nodes[k] and "Longitude" in raw.nodes[k] for k in ids)
    positions = (np.array([[float(raw.nodes[k]["Latitude"]), float(raw.nodes[k]["Longitude"])] for k in ids])
                 if has_position else None)
    edges = []
    for u, v in _file_edge_order(path, raw):
        data = raw[u][v]
        if "distance" in data:
            distance_km = float(data["distance"])
        elif has_position:
            (lat1, lon1), (lat2, lon2) = positions[index[u]], positions[index[v]]
            distance_km = great_circle_km(lat1, lon1, lat2, lon2)
        else:
            raise ValueError(f"GML file {str(path)!r}: edge ({u}, {v}) has no 'distance' and the nodes "
                             "have no Latitude/Longitude to compute one")
        edges.append((index[u], index[v], distance_km))
    return _build(name or path.stem, names, edges, positions, source=str(path.name))


def _file_edge_order(path: Path, raw: nx.Graph) -> list[tuple]:
    """The edges in the order the file lists them (networkx's adjacency order, and so tie-breaking
    in shortest paths, follows it); falls back to networkx's edge order when the file is unusual."""
    text = path.read_text(encoding="utf-8", errors="replace")
    listed = []
    for block in re.finditer(r"\bedge\s*\[([^\[\]]*)\]", text):
        source = re.search(r"\bsource\s+(-?\d+)", block.group(1))
        target = re.search(r"\btarget\s+(-?\d+)", block.group(1))
        if source is None or target is None:
            break
        listed.append((int(source.group(1)), int(target.group(1))))
    seen, ordered = set(), []
    for u, v in listed:
        if raw.has_edge(u, v) and frozenset((u, v)) not in seen:
            seen.add(frozenset((u, v)))
            ordered.append((u, v))
    if len(ordered) != raw.number_of_edges():
        return list(raw.edges())
    return ordered


def resolve_network_name(network: str) -> str:
    """The canonical built-in name for `network` (aliases resolved), or ValueError."""
    key = network.strip().lower()
    key = NETWORK_ALIASES.get(key, key)
    if key not in NETWORKS:
        known = ", ".join(list(NETWORKS) + [f"{a} (= {b})" for a, b in NETWORK_ALIASES.items()])
        raise ValueError(f"unknown network {network!r}: built-ins are {known}, or give a path to a .gml file")
    return key


@functools.lru_cache(maxsize=None)
def _load_builtin(name: str) -> Underlay:
    text = resources.files("fedcdl.topologies").joinpath("data", f"{name}.json").read_text(encoding="utf-8")
    return underlay_from_json(json.loads(text))


@functools.lru_cache(maxsize=32)
def _load_path(path: str) -> Underlay:
    return underlay_from_gml(path)


RANDOM_PREFIX = "random:"


def random_underlay(silos: int, seed: int = 0) -> Underlay:
    """A synthetic underlay of ``silos`` sites for scale runs (``random:N[:SEED]``): sites drawn
    uniformly over a continental box (lat 30..50, lon -120..-70, about the contiguous US), linked
    by their Euclidean minimum spanning tree (so it is connected) plus each site's two nearest
    neighbours, as long-haul networks are; links are great-circle km. Same (N, SEED), same graph."""
    if not 2 <= silos <= 1000:
        raise ValueError(f"random underlay: {silos} silos; expected 2..1000")
    rng = np.random.default_rng([silos, seed, 2024])
    positions = np.column_stack([rng.uniform(30.0, 50.0, silos), rng.uniform(-120.0, -70.0, silos)])
    km = np.array([[great_circle_km(*positions[i], *positions[j]) for j in range(silos)] for i in range(silos)])
    complete = nx.Graph()
    complete.add_weighted_edges_from((i, j, km[i, j]) for i in range(silos) for j in range(i + 1, silos))
    pairs = {tuple(sorted(e)) for e in nx.minimum_spanning_edges(complete, algorithm="prim", data=False)}
    for i in range(silos):
        for j in np.argsort(km[i])[1:3]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    edges = [(u, v, float(km[u, v])) for u, v in sorted(pairs)]
    names = [f"site-{i}" for i in range(silos)]
    return _build(f"random-{silos}-s{seed}", names, edges, positions, source=f"random:{silos}:{seed}")


def _random_spec(text: str) -> tuple[int, int]:
    parts = text[len(RANDOM_PREFIX):].split(":")
    try:
        if len(parts) > 2:
            raise ValueError
        return int(parts[0]), int(parts[1]) if len(parts) == 2 else 0
    except ValueError:
        raise ValueError(f"topology {text!r}: expected random:N or random:N:SEED (integers)") from None


@functools.lru_cache(maxsize=8)
def _load_random(silos: int, seed: int) -> Underlay:
    return random_underlay(silos, seed)


def load_underlay(network: str | Path | Underlay) -> Underlay:
    """A built-in underlay by name ("gaia", "amazon_us" or "nws", "geantdistance", "exodus",
    "ebone"), a synthetic one (``random:N[:SEED]``, :func:`random_underlay`) or any GML file by
    path. Cached: the same name gives the same object."""
    if isinstance(network, Underlay):
        return network
    text = str(network)
    if text.lower().startswith(RANDOM_PREFIX):
        return _load_random(*_random_spec(text.lower()))
    if isinstance(network, Path) or text.lower().endswith(".gml") or "/" in text or "\\" in text:
        resolved = Path(text).expanduser().resolve()
        if not resolved.is_file():
            raise ValueError(f"GML file {text!r}: not found")
        return _load_path(str(resolved))
    return _load_builtin(resolve_network_name(text))
