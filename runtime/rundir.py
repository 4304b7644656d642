"""The run directory layout: one place that names every file a run leaves.

    config.toml            the run configuration every process read
    secret                 the run's HMAC key (mode 0600)
    pids.json              role / silo id -> PID (Zenoh runs)
    records/silo-<i>.jsonl one row per round per silo (timings, bytes, heard / missed)
    records/coordinator.jsonl  cycle times and evaluations per round
    records/own-test-<i>.json  silo i's own final models scored on its own test (and validation) frames
    records/run.json       run facts (parameter count, baselines, final hashes, wall time)
    backbones/silo-<i>.safetensors, backbones/global.safetensors   final weights (a table keeps only
                           the global one, unless --keep-weights)
    checkpoints/<role>/    periodic checkpoints
    summary.json           the headline numbers
    plots/*.png            convergence and cycle-time plots
    logs/<role>.log        each process's output (Zenoh runs)

Every process writes into it and the reports read it all, so it lives in ``runtime``.
"""

from __future__ import annotations

import contextlib
import os
import secrets as _secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fedcdl.runtime.records import read_jsonl
from fedcdl.runtime.storage import atomic_write_bytes, atomic_write_json


@dataclass(frozen=True)
class RunDir:
    root: Path

    @property
    def config(self) -> Path:
        return self.root / "config.toml"

    @property
    def secret(self) -> Path:
        return self.root / "secret"

    @property
    def pids(self) -> Path:
        return self.root / "pids.json"

    @property
    def records(self) -> Path:
        return self.root / "records"

    def silo_records(self, silo_id: int) -> Path:
        return self.records / f"silo-{silo_id}.jsonl"

    def own_test_scores(self, silo_id: int) -> Path:
        """records/own-test-<i>.json: silo i's own final model(s) on its own test frames."""
        return self.records / f"own-test-{silo_id}.json"

    @property
    def coordinator_records(self) -> Path:
        return self.records / "coordinator.jsonl"

    def backbone(self, silo_id: int) -> Path:
        return self.root / "backbones" / f"silo-{silo_id}.safetensors"

    @property
    def global_backbone(self) -> Path:
        return self.root / "backbones" / "global.safetensors"

    @property
    def summary(self) -> Path:
        return self.root / "summary.json"

    @property
    def plots(self) -> Path:
        return self.root / "plots"

    @property
    def logs(self) -> Path:
        return self.root / "logs"

    def checkpoints(self, role: str) -> Path:
        return self.root / "checkpoints" / role

    def drop_silo_weights(self) -> int:
        """Remove each silo's final backbone and every checkpoint of a finished run, keeping the
        fleet's model (``backbones/global.safetensors``), the records and the summary; returns the
        bytes freed. For tables of hundreds of runs, whose results are their summaries: 11 silo
        backbones a run filled a disk once (60 runs of the backbones table took 6.2 GB)."""
        if not self.finished():
            raise ValueError(f"{self.root}: the run is not finished; its silos' weights are what a resume needs")
        freed = 0
        paths = sorted((self.root / "backbones").glob("silo-*.safetensors"))
        paths += sorted(p for p in (self.root / "checkpoints").rglob("*") if p.is_file())
        for path in paths:
            with contextlib.suppress(FileNotFoundError):
                size = path.stat().st_size
                path.unlink()
                freed += size
        return freed

    def create(self) -> "RunDir":
        for folder in (self.root, self.records, self.root / "backbones", self.plots, self.logs):
            folder.mkdir(parents=True, exist_ok=True)
        return self

    def write_secret(self) -> bytes:
        key = _secrets.token_bytes(32)
        atomic_write_bytes(self.secret, key.hex().encode(), mode=0o600)
        return key

    def read_secret(self) -> bytes:
        try:
            text = self.secret.read_text().strip()
        except FileNotFoundError:
            raise FileNotFoundError(f"{self.secret}: the run secret is missing (was the run launched?)") from None
        if os.stat(self.secret).st_mode & 0o077:
            raise PermissionError(f"{self.secret}: must not be readable by group or others (chmod 600)")
        try:
            key = bytes.fromhex(text)
        except ValueError:
            raise ValueError(f"{self.secret}: not a hex key") from None
        from fedcdl.proto.secret import check_secret

        return check_secret(key, str(self.secret))

    @property
    def failures(self) -> Path:
        """records/failures.json: process name -> exit status, kept current by the launcher."""
        return self.records / "failures.json"

    @property
    def membership(self) -> Path:
        """records/membership.json: silos out of the run (absent, diverged), by the coordinator."""
        return self.records / "membership.json"

    def failed_processes(self) -> dict[str, int]:
        import json

        try:
            return json.loads(self.failures.read_text())
        except (FileNotFoundError, ValueError):
            return {}

    @property
    def resume_plan(self) -> Path:
        return self.root / "resume.json"

    def resume_round_limit(self, run_id: str | None = None) -> int | None:
        """The round a whole-run resume restarts after, if the launcher fixed one (resume.json);
        a plan made for another run is refused, never followed."""
        import json

        if not self.resume_plan.exists():
            return None
        plan = json.loads(self.resume_plan.read_text())
        if run_id is not None and plan.get("run_id") != run_id:
            raise ValueError(f"{self.resume_plan}: a resume plan of run {plan.get('run_id')!r}, not {run_id!r}")
        return int(plan["last_completed_round"])

    def finished(self) -> bool:
        """Whether the run has its final model: a finished run, which no later command changes."""
        return self.global_backbone.exists()

    def read_summary(self) -> dict[str, Any]:
        import json

        try:
            return json.loads(self.summary.read_text())
        except (FileNotFoundError, ValueError):
            return {}

    def silo_rows(self, silos: int) -> dict[int, list[dict[str, Any]]]:
        return {i: read_jsonl(self.silo_records(i)) for i in range(silos) if self.silo_records(i).exists()}

    def coordinator_rows(self) -> list[dict[str, Any]]:
        return read_jsonl(self.coordinator_records) if self.coordinator_records.exists() else []


def percentiles(values: list[float]) -> dict[str, float | None]:
    clean = [v for v in values if v is not None and np.isfinite(v)]
    if not clean:
        return {"mean": None, "p50": None, "p95": None, "count": 0}
    arr = np.asarray(clean, dtype=np.float64)
    return {"mean": float(arr.mean()), "p50": float(np.percentile(arr, 50)),
            "p95": float(np.percentile(arr, 95)), "count": int(arr.size)}


def write_summary(run_dir: RunDir, summary: dict[str, Any]) -> Path:
    return atomic_write_json(run_dir.summary, summary)
