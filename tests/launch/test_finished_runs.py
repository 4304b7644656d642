"""A finished run's result is final: no later command but a new run with --force changes its
model, and no initial model is ever written where a result is read from (real processes over
real Zenoh)."""

from __future__ import annotations

import hashlib
import json

import pytest

from fedcdl.launch.launcher import prepare
from fedcdl.runtime.rundir import RunDir
from runs_support import fedcdl, tiny_config

pytestmark = pytest.mark.process


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_resuming_a_finished_run_changes_nothing_and_says_so(triangle, tmp_path):
    gml, data = triangle
    out = tmp_path / "run"
    first = fedcdl("run", "--mode", "dfl", "--algo", "plain", "--topology", str(gml), "--rounds", "3",
                   "--batch-size", "8", "--data", str(data), "--bus", "zenoh", "--deadline", "20", "--out", str(out))
    assert first.returncode == 0, first.stdout + first.stderr
    layout = RunDir(out)
    model, summary = _sha(layout.global_backbone), layout.summary.read_text()
    assert json.loads(summary)["global_hash"]
    again = fedcdl("run", "--resume", str(out))
    assert again.returncode == 0, again.stdout + again.stderr
    assert "the run is finished" in again.stdout and "nothing to resume" in again.stdout, again.stdout
    by_hand = fedcdl("coordinator", "--run-dir", str(out), "--resume")
    assert by_hand.returncode == 0, by_hand.stdout + by_hand.stderr
    assert _sha(layout.global_backbone) == model and layout.summary.read_text() == summary
    forced = fedcdl("run", "--mode", "dfl", "--algo", "plain", "--topology", str(gml), "--rounds", "3",
                    "--batch-size", "8", "--data", str(data), "--bus", "zenoh", "--deadline", "20", "--out", str(out),
                    "--force")
    assert forced.returncode == 0, forced.stdout + forced.stderr
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("run.old-")]
    assert len(aside) == 1 and _sha(aside[0] / "backbones" / "global.safetensors") == model


def test_a_run_called_off_writes_no_global_model(triangle, tmp_path):
    """Too few silos by the join deadline: the run fails and leaves no model to export."""
    gml, data = triangle
    layout = RunDir(tmp_path / "run")
    prepare(layout, tiny_config(gml, data, rounds=2, min_silos=3, join_deadline_s=2.0))
    result = fedcdl("coordinator", "--run-dir", str(layout.root), timeout=120)
    assert result.returncode == 7, result.stdout + result.stderr
    assert not layout.global_backbone.exists()
    summary = json.loads(layout.summary.read_text())
    assert summary["status"] == "failed" and summary["global_hash"] is None
