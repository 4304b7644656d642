"""A method from another installed package: a tiny plug-in distribution is built into a wheel and
installed (into a folder of this test) with a ``fedcdl.methods`` entry point; a fresh ``fedcdl``
process with that folder on its path lists it in ``run --help``, takes its flag and runs it over
the memory bus. No file of the tree is edited; without the entry-point lookup the method is
unknown and the run is refused."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest

PLUGIN = textwrap.dedent('''
    """A plug-in method: plain local steps on a loss scaled by its own setting."""
    from dataclasses import dataclass

    from fedcdl.learn.method import Method, MethodSettings, option
    from fedcdl.learn.methods.plain import Plain


    @dataclass(frozen=True)
    class ScaledSettings(MethodSettings):
        scale: float = option(1.0, "factor on the regression loss", low=0.0, high=10.0, flag="scaled-factor")


    class Scaled(Plain):
        name = "scaled"

        def step(self, learner, images, labels, round_k):
            from fedcdl.learn.cdl import regression_loss

            learner.backbone_opt.zero_grad(set_to_none=True)
            loss = self.settings.scale * regression_loss(learner.forward(learner.backbone, images), labels)
            loss.backward()
            learner.backbone_opt.step()
            return {"loss": float(loss.detach()), "regression": float(loss.detach()) / self.settings.scale}


    METHOD = Method("scaled", Scaled, settings=ScaledSettings, summary="L_lr times a factor (a plug-in)")
''')


@pytest.fixture(scope="module")
def plugin_path(tmp_path_factory) -> Path:
    """The plug-in built from its source tree into a wheel and installed into a folder (its
    own dist-info with the entry point), as any package would be."""
    source = tmp_path_factory.mktemp("plugin-src")
    (source / "fedcdl_scaled").mkdir()
    (source / "fedcdl_scaled" / "__init__.py").write_text(PLUGIN)
    (source / "pyproject.toml").write_text(textwrap.dedent('''
        [build-system]
        requires = ["setuptools>=61"]
        build-backend = "setuptools.build_meta"

        [project]
        name = "fedcdl-scaled"
        version = "0.1"

        [project.entry-points."fedcdl.methods"]
        scaled = "fedcdl_scaled"

        [tool.setuptools]
        packages = ["fedcdl_scaled"]
    '''))
    target = tmp_path_factory.mktemp("plugin-site")
    # built into a wheel by setuptools' own build backend (what pip runs), then installed as pip
    # installs a pure-Python wheel: unpacked into the target folder (no pip needed: .ci/run's
    # venv has none)
    wheels = tmp_path_factory.mktemp("plugin-wheel")
    done = subprocess.run([sys.executable, "-c", f"from setuptools import build_meta; "
                           f"print(build_meta.build_wheel({str(wheels)!r}))"],
                          cwd=source, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stdout + done.stderr
    with zipfile.ZipFile(wheels / done.stdout.strip().splitlines()[-1]) as wheel:
        wheel.extractall(target)
    assert list(target.glob("fedcdl_scaled-0.1.dist-info/entry_points.txt"))
    return target


def _fedcdl(plugin: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(plugin), os.environ.get("PYTHONPATH", "")]),
           "COLUMNS": "300"}
    return subprocess.run([sys.executable, "-m", "fedcdl", *args], capture_output=True, text=True, env=env,
                          timeout=240)


def test_an_installed_plugin_method_runs_over_the_memory_bus(plugin_path, triangle, tmp_path):
    gml, data = triangle
    shown = _fedcdl(plugin_path, "run", "--help")
    assert shown.returncode == 0 and "scaled" in shown.stdout and "--scaled-factor" in shown.stdout, shown.stdout
    out = tmp_path / "run"
    done = _fedcdl(plugin_path, "run", "--mode", "dfl", "--algo", "scaled", "--scaled-factor", "2", "--bus", "memory",
                   "--topology", str(gml), "--data", str(data), "--rounds", "2", "--batch-size", "8", "--out", str(out))
    assert done.returncode == 0, done.stdout + done.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["algo"] == "scaled" and summary["objective_settings"] == {"scale": 2.0}
    assert len(summary["backbone_hashes"]) == 3


def test_without_the_plugin_on_the_path_the_method_is_refused(triangle, tmp_path):
    gml, data = triangle
    done = _fedcdl(tmp_path, "run", "--algo", "scaled", "--bus", "memory", "--topology", str(gml),
                   "--data", str(data), "--rounds", "1", "--out", str(tmp_path / "run"))
    assert done.returncode == 2 and "scaled" in done.stderr and not (tmp_path / "run").exists()
