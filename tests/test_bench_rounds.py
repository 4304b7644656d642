"""The benchmarks' round-time arithmetic (bench/bench_overhead.py, bench/bench_flower.py); no Flower needed."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import bench_flower  # noqa: E402
import bench_overhead  # noqa: E402


def rows(ends: dict[str, list[int]]) -> dict[str, list[dict]]:
    return {silo: [{"round": k, "end_ns": t} for k, t in enumerate(stamps)] for silo, stamps in ends.items()}


def test_a_round_ends_when_its_last_silo_does():
    records = rows({"silo-0": [10, 30, 55], "silo-1": [12, 29, 60]})
    assert bench_overhead.round_ends_ns(records, 3) == [12, 30, 60]
    assert bench_overhead.round_times(records, 3) == pytest.approx([18e-9, 30e-9])


def test_a_round_no_silo_recorded_is_an_error():
    with pytest.raises(ValueError, match="round 2"):
        bench_overhead.round_ends_ns(rows({"silo-0": [1, 2]}), 3)


def test_silo_records_reads_every_silo_file(tmp_path: Path):
    (tmp_path / "records").mkdir()
    (tmp_path / "records" / "silo-0.jsonl").write_text(json.dumps({"round": 0, "end_ns": 5}) + "\n\n")
    (tmp_path / "records" / "coordinator.jsonl").write_text(json.dumps({"round": 0}) + "\n")
    assert bench_overhead.silo_records(tmp_path) == {"silo-0": [{"round": 0, "end_ns": 5}]}


def test_per_round_leaves_out_the_rounds_before_first():
    ends = [0, 2_000_000_000, 5_000_000_000, 6_000_000_000]
    assert bench_flower.per_round(ends) == pytest.approx([2.0, 3.0, 1.0])
    assert bench_flower.per_round(ends, first=2) == pytest.approx([3.0, 1.0])
    assert bench_flower.per_round(ends, first=0) == pytest.approx([2.0, 3.0, 1.0])  # round 0 has no start


def test_cpu_between_takes_the_samples_inside_the_window():
    samples = [(0, {"silo": 1.0}), (10, {"silo": 2.0}), (20, {"silo": 4.0, "coordinator": 0.5}), (30, {"silo": 9.0})]
    span, cpu = bench_flower.cpu_between(samples, 5, 25)
    assert span == pytest.approx(10e-9)
    assert cpu == {"silo": 2.0, "coordinator": 0.5}
    assert bench_flower.cpu_between(samples, 5, 15) == (0.0, {})
