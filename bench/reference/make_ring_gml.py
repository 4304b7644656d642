"""Write the reference's ring.gml from fedcdl's Gaia ring and assert W = (I + Adj) / 2 equals A."""
import sys
from pathlib import Path
import networkx as nx
import numpy as np
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from fedcdl.runtime.settings import RunConfig
from fedcdl.runtime.session import build_run_overlay
from fedcdl.learn.learner import exchanged_float_count, init_model

out = sys.argv[1]
config = RunConfig(topology="gaia", overlay="ring", mode="dfl", algo="plain", model="dronet", silos=11)
A = np.asarray(build_run_overlay(config, exchanged_float_count(init_model("dronet", 200, 0))).consensus_matrix(0))
graph = nx.DiGraph(); graph.add_nodes_from(range(11))
graph.add_edges_from((i, j) for i in range(11) for j in range(11) if i != j and A[i, j] > 0)
nx.write_gml(graph, out, stringizer=str)
back = nx.read_gml(out)
W = (nx.to_numpy_array(back, weight=None) + np.eye(11)) / 2
assert np.array_equal(W, A), (W, A)
print("ring edges (i <- j):", [(i, j) for i in range(11) for j in range(11) if i != j and A[i, j] > 0])
