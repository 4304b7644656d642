"""`--log tensorboard`: the run's records as TensorBoard scalars, read back from the event files."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from typer.testing import CliRunner

from fedcdl.cli.app import app

runner = CliRunner()


def _run(triangle, out: Path, *extra: str):
    gml, data = triangle
    return runner.invoke(app, ["run", "--bus", "memory", "--topology", str(gml), "--data", str(data),
                               "--mode", "dfl", "--algo", "cdl", "--rounds", "3", "--eval-every", "1",
                               "--batch-size", "4", "--out", str(out), *extra])


def _events(run_dir: Path) -> dict[str, dict[int, float]]:
    files = list((run_dir / "tensorboard").glob("events.out.tfevents.*"))
    assert len(files) == 1, files
    accumulator = EventAccumulator(str(run_dir / "tensorboard"), size_guidance={"scalars": 0})
    accumulator.Reload()
    out: dict[str, dict[int, float]] = {}
    for tag in accumulator.Tags()["scalars"]:
        events = accumulator.Scalars(tag)
        assert len({e.step for e in events}) == len(events), f"{tag}: a round written twice"
        out[tag] = {e.step: e.value for e in events}
    return out


def _jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _expected(run_dir: Path) -> dict[str, dict[int, float]]:
    """The scalars written out by hand from the record files."""
    coordinator = _jsonl(run_dir / "records" / "coordinator.jsonl")
    silos = {int(p.stem.split("-")[1]): _jsonl(p) for p in (run_dir / "records").glob("silo-*.jsonl")}
    expected: dict[str, dict[int, float]] = {}
    for row in coordinator:
        if row.get("rmse") is not None:
            expected.setdefault("eval/rmse", {})[row["round"]] = row["rmse"]
            expected.setdefault("eval/mae", {})[row["round"]] = row["mae"]
        if row.get("curve_rmse") is not None:
            expected.setdefault("curve/rmse", {})[row["round"]] = row["curve_rmse"]
        if row.get("cycle_time_ms") is not None and math.isfinite(row["cycle_time_ms"]):
            expected.setdefault("cycle/measured_ms", {})[row["round"]] = row["cycle_time_ms"]
    for column in ("t_train", "t_encode", "t_publish", "t_wait", "t_mix"):
        for silo, rows in silos.items():
            expected[f"silo-{silo}/{column}_ms"] = {row["round"]: row[column] * 1e3 for row in rows}
        rounds = sorted({row["round"] for rows in silos.values() for row in rows})
        expected[f"cycle/{column}_ms"] = {
            k: float(np.mean([row[column] * 1e3 for rows in silos.values() for row in rows if row["round"] == k]))
            for k in rounds}
    # the named parts of docs/CYCLE_TIME.md, by hand: the mean over silos of each round
    for part, columns in (("compute", ("t_train",)), ("encode_publish", ("t_encode", "t_publish")),
                          ("mixing", ("t_mix",))):
        expected[f"breakdown/{part}_ms"] = {
            k: float(np.mean([sum(row[c] for c in columns) * 1e3 for rows in silos.values() for row in rows
                              if row["round"] == k])) for k in rounds}
    cycles: dict[int, list[float]] = {}
    for rows in silos.values():
        by_round = {row["round"]: row["end_ns"] for row in rows}
        for k in by_round:
            if k - 1 in by_round:
                cycles.setdefault(k, []).append((by_round[k] - by_round[k - 1]) / 1e6)
    expected["breakdown/silo_cycle_ms"] = {k: float(np.mean(v)) for k, v in cycles.items()}
    expected["train/divergence"] = {k: float(np.mean([row["divergence"] for rows in silos.values()
                                                      for row in rows if row["round"] == k]))
                                    for k in sorted({row["round"] for row in silos[0]})}
    return expected


def _assert_written(events: dict[str, dict[int, float]], expected: dict[str, dict[int, float]]) -> None:
    for tag, by_round in expected.items():
        assert tag in events, f"{tag} not written; written: {sorted(events)}"
        assert sorted(events[tag]) == sorted(by_round), tag
        for k, value in by_round.items():
            assert events[tag][k] == np.float32(value), (tag, k, events[tag][k], value)  # stored as float32


def test_run_writes_the_records_as_tensorboard_scalars(tmp_path, triangle):
    out = tmp_path / "run"
    result = _run(triangle, out, "--log", "tensorboard")
    assert result.exit_code == 0, result.output
    events = _events(out)
    expected = _expected(out)
    assert set(expected["eval/rmse"]) == {0, 1, 2}
    assert all(len(expected[f"cycle/{c}_ms"]) == 3 for c in ("t_train", "t_wait"))
    assert set(expected["breakdown/silo_cycle_ms"]) == {1, 2}  # a silo's cycle needs the round before
    _assert_written(events, expected)
    summary = json.loads((out / "summary.json").read_text())
    assert events["eval/rmse"][2] == np.float32(summary["rmse"])
    assert [[k, v] for k, v in sorted(events["curve/rmse"].items())] == \
        [[k, float(np.float32(v))] for k, v in summary["rmse_curve"]]


def test_report_writes_them_for_any_run_and_rewriting_replaces(tmp_path, triangle):
    out = tmp_path / "run"
    assert _run(triangle, out).exit_code == 0
    assert not (out / "tensorboard").exists()  # not asked for: nothing written
    first = runner.invoke(app, ["report", str(out), "--log", "tensorboard"])
    assert first.exit_code == 0, first.output
    _assert_written(_events(out), _expected(out))
    again = runner.invoke(app, ["report", str(out), "--log", "tensorboard"])
    assert again.exit_code == 0, again.output
    _assert_written(_events(out), _expected(out))  # one event file, each round once
    assert not [p for p in out.iterdir() if p.name.startswith(".tensorboard")]


def test_without_the_extra_one_line_and_nothing_created(tmp_path, triangle, monkeypatch):
    for name in [name for name in sys.modules if name == "tensorboard" or name.startswith("tensorboard.")]:
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.setitem(sys.modules, "tensorboard", None)
    out = tmp_path / "run"
    result = _run(triangle, out, "--log", "tensorboard")
    assert result.exit_code == 2
    assert result.output.strip() == "error: --log tensorboard needs the tensorboard package: " \
                                    "pip install 'fedcdl[tensorboard]'"
    assert not out.exists()
    plain = _run(triangle, out)  # tracking not asked for: the missing package changes nothing
    assert plain.exit_code == 0, plain.output


def test_an_unknown_tracker_is_a_usage_error(tmp_path, triangle):
    out = tmp_path / "run"
    result = _run(triangle, out, "--log", "wandb")
    assert result.exit_code == 2
    assert "'wandb' is not one of 'none', 'tensorboard'" in " ".join(result.output.replace("│", " ").split())
    assert not out.exists()
