"""The distribution installs one import name, ``fedcdl``, and every file of the role folders.

The role folders sit at the top of the repository (``proto/``, ``silo/``, ...) and are mapped
to ``fedcdl.<role>`` by pyproject.toml; a wheel built from a copy of the tree must hold
nothing else at its top level (``proto`` is also proto-plus's module name), and must miss no
module or data file of the tree.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROLES = ("proto", "topologies", "runtime", "learn", "silo", "coordinator", "launch", "cli")


def build_wheel(tmp_path: Path) -> Path:
    tree = tmp_path / "src"
    tree.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, tree / name)
    for folder in (*ROLES, "fedcdl"):
        shutil.copytree(REPO / folder, tree / folder, ignore=shutil.ignore_patterns("__pycache__"))
    out = tmp_path / "dist"
    code = ("import sys; from setuptools import build_meta; "
            "print(build_meta.build_wheel(sys.argv[1]))")
    done = subprocess.run([sys.executable, "-c", code, str(out)], cwd=tree, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    return out / done.stdout.strip().splitlines()[-1]


def test_the_wheel_holds_one_top_level_name_and_every_file_of_the_tree(tmp_path):
    wheel = build_wheel(tmp_path)
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names}
    assert {t for t in top if not t.endswith(".dist-info")} == {"fedcdl"}
    expected = {f"fedcdl/{p.relative_to(REPO)}" for role in ROLES for p in (REPO / role).rglob("*")
                if p.is_file() and p.suffix in (".py", ".json") and "__pycache__" not in p.parts}
    expected |= {"fedcdl/__init__.py", "fedcdl/__main__.py"}
    assert expected - set(names) == set()
    entry = next(n for n in names if n.endswith("entry_points.txt"))
    assert "fedcdl = fedcdl.cli.app:main" in zipfile.ZipFile(wheel).read(entry).decode()


def test_python_m_fedcdl_answers_from_outside_the_tree(tmp_path):
    done = subprocess.run([sys.executable, "-m", "fedcdl", "--version"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stdout.startswith("fedcdl "), done.stderr
    bare = subprocess.run([sys.executable, "-c", "import proto"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=60)
    assert bare.returncode != 0 and "No module named 'proto'" in bare.stderr
