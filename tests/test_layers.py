"""The tree's architecture, checked from the code's own imports (every import, lazy ones too).

Roles import in one direction (docs/ARCHITECTURE.md): proto, topologies <- runtime <- learn <-
silo, coordinator <- launch <- cli (the two roles never import each other); proto and topologies import nothing of ours, cli is imported
by nothing, and no files import each other in a circle. Every import of ours goes through
the one installed name, ``fedcdl.<role>``: a bare ``import proto`` would load a second copy
of a module (or someone else's ``proto``). The checker is tested on a small
tree with one arrow reversed, so a broken rule cannot pass unnoticed.
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# silo and coordinator share a floor: neither role imports the other; both build on learn
LAYERS = {"proto": 0, "topologies": 0, "runtime": 1, "learn": 2, "silo": 3, "coordinator": 3, "launch": 4, "cli": 5}


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def bare_imports(root: Path) -> list[str]:
    """``file: module`` for every import of one of our roles that bypasses ``fedcdl.``."""
    found = []
    for path in sorted(p for pkg in [*LAYERS, "fedcdl", "tests", "bench", "experiments"] for p in (root / pkg).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            found += [f"{path.relative_to(root)}: {n}" for n in names if n.split(".")[0] in LAYERS]
    return found


def imports_of(root: Path) -> dict[str, set[str]]:
    """module -> the modules of our packages it imports (resolved to files that exist), named
    by their folder in the tree (``fedcdl.silo.dfl`` is ``silo.dfl``)."""
    modules = {module_name(root, p): p for pkg in LAYERS for p in (root / pkg).rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        targets: set[str] = set()
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, ast.Import):
                wanted = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
                wanted = [base] + [f"{base}.{alias.name}" for alias in node.names]
            else:
                continue
            for target in wanted:
                target = target.removeprefix("fedcdl.")
                while target and target not in modules:
                    target = target.rpartition(".")[0]
                if target and target != name and target.split(".")[0] in LAYERS:
                    targets.add(target)
        graph[name] = targets
    return graph


def layer_violations(graph: dict[str, set[str]]) -> list[str]:
    bad = []
    for source, targets in graph.items():
        src_pkg = source.split(".")[0]
        for target in targets:
            dst_pkg = target.split(".")[0]
            if dst_pkg != src_pkg and LAYERS[dst_pkg] >= LAYERS[src_pkg]:
                bad.append(f"{source} -> {target}")
    return sorted(bad)


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []
    counter = [0]

    def visit(node: str) -> None:
        index[node] = low[node] = counter[0]
        counter[0] += 1
        stack.append(node)
        on_stack.add(node)
        for nxt in graph.get(node, ()):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                top = stack.pop()
                on_stack.discard(top)
                component.append(top)
                if top == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


# what no role may import: a concrete transport (a bus is built by proto/factory.py from the
# settings), and, for the coordinator, the silo role's own modules
FORBIDDEN = {"silo": ("proto.zenoh_bus", "proto.memory_bus"), "coordinator": ("proto.zenoh_bus", "proto.memory_bus", "silo"),
             "launch": ("proto.zenoh_bus", "proto.memory_bus")}


def forbidden_imports(graph: dict[str, set[str]]) -> list[str]:
    """``source -> target`` for every import :data:`FORBIDDEN` rules out."""
    return sorted(f"{source} -> {target}" for source, targets in graph.items() for target in targets
                  for banned in FORBIDDEN.get(source.split(".")[0], ())
                  if target == banned or target.startswith(banned + "."))


def test_no_role_names_a_transport_and_no_coordinator_imports_the_silo_role():
    assert forbidden_imports(imports_of(REPO)) == []


def test_the_transport_check_fails_on_such_an_import(tmp_path):
    for pkg in ("proto", "silo", "coordinator", "launch"):
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "proto" / "zenoh_bus.py").write_text("")
    (tmp_path / "silo" / "base.py").write_text("")
    (tmp_path / "silo" / "process.py").write_text("def f():\n    from fedcdl.proto.zenoh_bus import ZenohBus\n")
    (tmp_path / "coordinator" / "server.py").write_text("from fedcdl.silo.base import robustness_of\n")
    (tmp_path / "launch" / "runner.py").write_text("import fedcdl.proto.zenoh_bus\n")
    assert forbidden_imports(imports_of(tmp_path)) == ["coordinator.server -> silo.base", "launch.runner -> proto.zenoh_bus",
                                                       "silo.process -> proto.zenoh_bus"]


def test_imports_go_one_way_and_never_in_a_circle():
    graph = imports_of(REPO)
    assert len(graph) > 50 and "silo.dfl" in graph and "cli.app" in graph
    assert layer_violations(graph) == []
    assert cycles(graph) == []
    assert not any(t.startswith("cli") for s, ts in graph.items() if not s.startswith("cli") for t in ts)
    assert bare_imports(REPO) == []


def test_the_checker_fails_on_a_reversed_arrow_and_on_a_circle(tmp_path):
    for pkg in ("proto", "silo", "runtime"):
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "proto" / "wire.py").write_text("from fedcdl.silo.node import Node  # reversed: proto -> silo\n")
    (tmp_path / "silo" / "node.py").write_text("import fedcdl.proto.wire\n")
    (tmp_path / "runtime" / "a.py").write_text("from fedcdl.runtime.b import f\n")
    (tmp_path / "runtime" / "b.py").write_text("def f():\n    from fedcdl.runtime.a import g  # lazy, still a circle\n")
    graph = imports_of(tmp_path)
    assert layer_violations(graph) == ["proto.wire -> silo.node"]
    assert ["proto.wire", "silo.node"] in cycles(graph) and ["runtime.a", "runtime.b"] in cycles(graph)


def test_the_checker_finds_an_import_that_bypasses_the_namespace(tmp_path):
    (tmp_path / "silo").mkdir()
    (tmp_path / "silo" / "node.py").write_text("from fedcdl.proto import wire\nfrom proto.keys import x\n")
    assert bare_imports(tmp_path) == ["silo/node.py: proto.keys"]


# Ray is an optional extra: one module imports it, so a user without `fedcdl[ray]` loses
# only `--launcher ray`. Tests and two benches (ours on Ray, Flower's Ray simulation) drive
# a cluster themselves and may import it.
RAY_IMPORTERS_ALLOWED = {"launch/ray_launcher.py", "bench/bench_ray.py", "bench/bench_flower.py"}


def ray_importers(root: Path) -> list[str]:
    """Files of the tree (outside tests/ and hidden folders) that import ``ray``, lazily or not."""
    found = []
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root)
        if rel.parts[0] == "tests" or any(part.startswith(".") for part in rel.parts):
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            if any(n.split(".")[0] == "ray" for n in names):
                found.append(rel.as_posix())
                break
    return found


def test_only_the_ray_launcher_imports_ray():
    assert "launch/ray_launcher.py" in ray_importers(REPO)
    assert set(ray_importers(REPO)) <= RAY_IMPORTERS_ALLOWED


def test_the_ray_check_finds_a_lazy_import(tmp_path):
    (tmp_path / "runtime").mkdir()
    (tmp_path / "runtime" / "a.py").write_text("def f():\n    from ray.util import placement_group\n")
    (tmp_path / "runtime" / "b.py").write_text("import rayon\nfrom .ray import x\n")
    assert ray_importers(tmp_path) == ["runtime/a.py"]
