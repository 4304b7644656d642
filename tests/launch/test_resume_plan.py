"""`fedcdl run --resume` plans: the newest round every process can restore, or a refusal
naming who lacks what; never a silent start over (which would truncate the records)."""

from __future__ import annotations

import json

import pytest
import torch

from fedcdl.launch.launcher import ResumeError, plan_resume
from fedcdl.runtime.checkpoint import save_checkpoint
from fedcdl.runtime.rundir import RunDir
from fedcdl.runtime.settings import RunConfig


def _run(tmp_path, **given):
    config = RunConfig().with_overrides(run_id="resumable", silos=3, rounds=10, **given)
    layout = RunDir(tmp_path).create()
    config.save(layout.config)
    return layout, config


def _save(layout, role, rounds, run_id="resumable"):
    for k in rounds:
        save_checkpoint(layout.checkpoints(role), k, {"w": torch.zeros(2)}, {"run_id": run_id}, keep=5)


def test_the_plan_is_the_newest_round_all_can_restore(tmp_path):
    layout, config = _run(tmp_path)
    _save(layout, "silo-0", [4, 9])
    _save(layout, "silo-1", [4, 9])
    _save(layout, "silo-2", [4])  # it stopped before its round-9 checkpoint
    assert plan_resume(layout, config) == 4
    plan = json.loads(layout.resume_plan.read_text())
    assert plan["run_id"] == "resumable" and plan["last_completed_round"] == 4
    assert layout.resume_round_limit("resumable") == 4
    with pytest.raises(ValueError, match="a resume plan of run 'resumable', not 'other'"):
        layout.resume_round_limit("other")


def test_a_silo_without_checkpoints_is_named_and_nothing_restarts(tmp_path):
    layout, config = _run(tmp_path)
    _save(layout, "silo-0", [4])
    _save(layout, "silo-2", [4], run_id="someone-else")
    with pytest.raises(ResumeError, match="no checkpoint of run resumable for silo-1, silo-2"):
        plan_resume(layout, config)
    assert not layout.resume_plan.exists()


def test_no_common_round_and_no_checkpoints_at_all_are_refused(tmp_path):
    layout, config = _run(tmp_path)
    _save(layout, "silo-0", [4])
    _save(layout, "silo-1", [9])
    _save(layout, "silo-2", [9])
    with pytest.raises(ResumeError, match=r"no round that every process can restore \(silo-0 has rounds \[4\]"):
        plan_resume(layout, config)
    layout2, config2 = _run(tmp_path / "never", checkpoint_every=0)
    with pytest.raises(ResumeError, match="checkpoint_every = 0"):
        plan_resume(layout2, config2)
