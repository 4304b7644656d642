"""RunDir.drop_silo_weights on real files: what a finished table run keeps and what it frees."""

from __future__ import annotations

import pytest

from fedcdl.runtime.rundir import RunDir


def _run_dir(tmp_path, finished: bool) -> RunDir:
    layout = RunDir(tmp_path / "run").create()
    for i in range(3):
        layout.backbone(i).write_bytes(b"w" * 1000)
        ckpt = layout.checkpoints(f"silo-{i}")
        ckpt.mkdir(parents=True)
        (ckpt / "round-00004.safetensors").write_bytes(b"c" * 500)
    layout.silo_records(0).write_text('{"round": 0}\n')
    (layout.root / "summary.json").write_text("{}")
    if finished:
        layout.global_backbone.write_bytes(b"g" * 1000)
    return layout


def test_a_finished_run_keeps_the_fleet_model_records_and_summary(tmp_path):
    layout = _run_dir(tmp_path, finished=True)
    assert layout.drop_silo_weights() == 3 * 1000 + 3 * 500
    assert not any(layout.backbone(i).exists() for i in range(3))
    assert not [p for p in (layout.root / "checkpoints").rglob("*") if p.is_file()]
    assert layout.global_backbone.read_bytes() == b"g" * 1000
    assert layout.silo_records(0).exists() and (layout.root / "summary.json").exists()
    assert layout.drop_silo_weights() == 0  # twice: nothing left to free


def test_an_unfinished_run_keeps_what_a_resume_needs(tmp_path):
    layout = _run_dir(tmp_path, finished=False)
    with pytest.raises(ValueError, match="not finished"):
        layout.drop_silo_weights()
    assert all(layout.backbone(i).exists() for i in range(3))
