"""Real runs: one OS process per silo plus the coordinator, over real Zenoh sessions on loopback.

Each test launches `fedcdl run --bus zenoh` on the 3-silo triangle (5 processes with the
launcher) on small images and checks the run against its in-memory twin, the same recorded
config run again on the memory bus in the test's own process.
"""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from fedcdl.proto.zenoh_bus import free_tcp_port
from fedcdl.runtime.cycle import PARTS as CYCLE_PARTS
from fedcdl.runtime.cycle import SUMMARY_KEYS as CYCLE_BREAKDOWN_KEYS
from runs_support import ROUNDS, fedcdl, memory_twin, records, run_args, summary_of, triangle_gml, wait_for

pytestmark = pytest.mark.process  # every test here starts real fedcdl processes



def _triangle_args(triangle, out: Path, mode: str, *extra: str) -> list[str]:
    gml, data = triangle
    args = run_args(data, out, mode, "zenoh", *extra)
    args[args.index("--topology") + 1] = str(gml)
    return args


def test_dfl_over_zenoh_matches_the_in_memory_run(triangle, tmp_path):
    """Peer mode, one process per silo: the same seed ends on the in-memory run's weights. Three
    silos say what eleven would (the 11-silo Gaia run over Zenoh is test_forkserver's capped run).
    Silos exec'd, each its own interpreter (FEDCDL_LAUNCH=exec; every other launcher run here
    forks them from fedcdl.launch.forkserver, the default on Linux)."""
    zenoh_run = fedcdl(*_triangle_args(triangle, tmp_path / "zenoh", "dfl"), env={"FEDCDL_LAUNCH": "exec"})
    assert zenoh_run.returncode == 0, zenoh_run.stdout + zenoh_run.stderr
    z = summary_of(tmp_path / "zenoh")
    m = memory_twin(tmp_path / "zenoh", tmp_path / "memory")
    assert z["bus"] == "zenoh" and m["bus"] == "memory"
    assert len(z["backbone_hashes"]) == 3 and len(set(z["backbone_hashes"].values())) == 3
    assert z["backbone_hashes"] == m["backbone_hashes"]
    assert z["rmse"] == m["rmse"]
    assert z["missed_rounds_by_silo"] == {}
    # the per-silo views over processes: each silo process scored its own final models on its own
    # test frames, the coordinator the fleet model on them; the same numbers as in one process
    assert {"fleet_pooled", "fleet_own", "own_own", "sub_own"} <= set(z["views"])
    for view in ("fleet_own", "own_own", "sub_own"):
        assert z["views"][view]["silos"] == 3
        assert z["views"][view]["per_silo_rmse"] == m["views"][view]["per_silo_rmse"], view
    assert z["views"]["own_own"]["per_silo_rmse"] != z["views"]["fleet_own"]["per_silo_rmse"]
    # every silo process wrote a record per round, with real bytes on the wire from its ring predecessor
    for i in range(3):
        rows = records(tmp_path / "zenoh", f"silo-{i}")
        assert [r["round"] for r in rows] == list(range(ROUNDS))
        assert all(r["bytes_tx"] > 100_000 and r["bytes_rx"] > 100_000 and len(r["heard"]) == 1 for r in rows)
    # docs/RUNTIME.md "Reading a run directory", the parts only a process run has: the 0600 secret,
    # pids.json, each role's log, and checkpoints/<role>/ (every silo checkpoints after its last round)
    out = tmp_path / "zenoh"
    assert stat.S_IMODE((out / "secret").stat().st_mode) == 0o600
    pids = json.loads((out / "pids.json").read_text())
    assert set(pids) == {"launcher", "coordinator", *(f"silo-{i}" for i in range(3))}
    for role in ["coordinator", *(f"silo-{i}" for i in range(3))]:
        assert (out / "logs" / f"{role}.log").is_file(), role
    for i in range(3):
        names = sorted(p.name for p in (out / "checkpoints" / f"silo-{i}").iterdir())
        assert names == [f"round-{ROUNDS - 1:06d}.safetensors"], (i, names)
    assert len({pid for name, pid in pids.items() if name != "launcher"}) == 4
    measured = z["cycle_time_ms_measured"]
    assert measured["count"] == ROUNDS and measured["mean"] > 0
    assert z["cycle_time_ms_simulated"] > 0
    # where each silo's round went, on the silos' clocks (docs/CYCLE_TIME.md): the parts add up to
    # the silo cycle, and transfer + receive (real frames between real processes) is measured
    parts = z["cycle_time_breakdown_ms"]
    assert CYCLE_BREAKDOWN_KEYS <= set(parts) and parts["transfer_measured"]
    assert parts["transfer_receive_ms"] > 0 and parts["flight_ms"] > 0 and parts["compute_ms"] > 0
    assert sum(parts[f"{part}_ms"] for part in CYCLE_PARTS) == pytest.approx(parts["silo_cycle_ms"])
    assert z["cycle_time_clock"].startswith("one clock")
    for i in range(3):
        assert all(0 < r["t_transfer"] <= r["t_wait"] for r in records(tmp_path / "zenoh", f"silo-{i}"))


def test_sfl_through_a_router_matches_the_in_memory_run(triangle, tmp_path):
    port = free_tcp_port()
    router = subprocess.Popen([sys.executable, "-m", "fedcdl", "router", "--listen",
                               f"tcp/127.0.0.1:{port}"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        zenoh_run = fedcdl(*_triangle_args(triangle, tmp_path / "zenoh", "sfl", "--zenoh-mode", "client",
                                           "--router", f"tcp/127.0.0.1:{port}"))
        assert zenoh_run.returncode == 0, zenoh_run.stdout + zenoh_run.stderr
    finally:
        router.terminate()
        router.wait(timeout=10)
    z = summary_of(tmp_path / "zenoh")
    m = memory_twin(tmp_path / "zenoh", tmp_path / "memory")
    assert z["backbone_hashes"] == m["backbone_hashes"]
    assert len(set(z["backbone_hashes"].values())) == 1  # every silo ends on the server's model
    assert z["global_hash"] == m["global_hash"]
    coordinator_rows = records(tmp_path / "zenoh", "coordinator")
    assert len(coordinator_rows) == ROUNDS and all(len(r["heard"]) == 3 for r in coordinator_rows)


@pytest.mark.parametrize("signum", [signal.SIGTERM])  # SIGKILL: tests/launch/test_chaos.py (kill-launcher)
def test_stopping_the_launcher_leaves_no_process_behind(triangle, tmp_path, signum):
    gml, data = triangle
    out = tmp_path / "run"
    args = run_args(data, out, "dfl", "zenoh")
    args[args.index("--rounds") + 1] = "500"
    args[args.index("--topology") + 1] = str(gml)
    launcher = subprocess.Popen([sys.executable, "-m", "fedcdl", *args],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    children: list[int] = []
    try:
        wait_for(lambda: (out / "pids.json").exists(), 60, "pids.json")
        pids = json.loads((out / "pids.json").read_text())
        children = [pid for name, pid in pids.items() if name != "launcher"]
        # the default launch on Linux: silos forked by one launch.forkserver process
        assert pids["launcher"] == launcher.pid and len(set(children)) == 5
        assert set(pids) == {"launcher", "coordinator", "forkserver", *(f"silo-{i}" for i in range(3))}
        wait_for(lambda: (out / "records" / "coordinator.jsonl").exists()
                  and (out / "records" / "coordinator.jsonl").stat().st_size > 0, 120, "a first round")
        os.kill(launcher.pid, signum)
        launcher.wait(timeout=30)

        def all_gone() -> bool:
            return not any(psutil.pid_exists(pid) and psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
                           for pid in children)

        wait_for(all_gone, 30, "every child to exit")
    finally:
        for pid in [launcher.pid, *children]:
            try:
                os.kill(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass


def _far_triangle_run(triangle, tmp_path, name: str, *extra: str, rounds: int = ROUNDS) -> Path:
    """A DFL run on a triangle with links of 1.3-2.1 s under the delay model (0.0085 ms/km)."""
    _, data = triangle
    gml = tmp_path / "far.gml"
    gml.write_text(triangle_gml(150_000.0, 200_000.0, 250_000.0))
    out = tmp_path / name
    args = run_args(data, out, "dfl", "zenoh", *extra)
    args[args.index("--topology") + 1] = str(gml)
    args[args.index("--rounds") + 1] = str(rounds)
    result = fedcdl(*args)
    assert result.returncode == 0, result.stdout + result.stderr
    return out


def _mixes_before_arrival(out: Path, rounds: int) -> tuple[list[tuple[int, int, int]], int]:
    """(i, j, k) where silo i mixed j's round-k message before it could have crossed the link
    (j sends round k once it has ended round k-1), and how many (i, j, k) were checked."""
    from fedcdl.runtime.session import build_run_overlay
    from fedcdl.runtime.settings import RunConfig
    from fedcdl.learn.learner import exchanged_float_count, init_model

    config = RunConfig.load(out / "config.toml")
    overlay = build_run_overlay(config, exchanged_float_count(init_model(config.model, 64, 0)))
    rows = {i: [json.loads(line) for line in (out / "records" / f"silo-{i}.jsonl").read_text().splitlines()]
            for i in range(3)}
    early, checked = [], 0
    for i in range(3):
        assert [r["round"] for r in rows[i]] == list(range(rounds))
        for k in range(1, rounds):
            for j in rows[i][k]["heard"]:
                transit_ns = overlay.transit_ms(j, i) * 1e6
                assert transit_ns > 1.2e9
                if rows[i][k]["end_ns"] < rows[j][k - 1]["end_ns"] + transit_ns:
                    early.append((i, j, k))
                checked += 1
    return early, checked


def test_emulate_wan_holds_each_message_until_its_delay_model_arrival(triangle, tmp_path):
    """With --emulate-wan no silo may mix round k before each in-neighbour's round-k message
    could have crossed its link (the control below shows the condition is not free)."""
    from fedcdl.runtime.settings import RunConfig

    out = _far_triangle_run(triangle, tmp_path, "run", "--emulate-wan")
    assert RunConfig.load(out / "config.toml").bus.emulate_wan
    early, checked = _mixes_before_arrival(out, ROUNDS)
    assert early == [] and checked == 3 * (ROUNDS - 1)
    summary = summary_of(out)
    assert summary["cycle_time_ms_measured"]["p50"] > 1200 and summary["cycle_time_ms_simulated"] > 1200


def test_without_emulate_wan_the_same_triangle_mixes_before_the_modelled_arrival(triangle, tmp_path):
    """The control: the same run without the hold mixes a neighbour's message long before its
    1.3 s+ link could have carried it (a tiny triangle's round takes a fraction of that)."""
    from fedcdl.runtime.settings import RunConfig

    out = _far_triangle_run(triangle, tmp_path, "control", rounds=2)
    assert not RunConfig.load(out / "config.toml").bus.emulate_wan
    early, checked = _mixes_before_arrival(out, 2)
    assert checked == 3 and early, "without --emulate-wan every mix still waited out the modelled link"


# Each method family once through real processes, each run against its in-memory twin. Families
# share a run where they combine (MATCHA's matchings, FADNet's model and the tracker in one DFL run;
# STAR's codec with FedProx's objective in one SFL run): a run is ~5 interpreters of start-up.
FAMILIES = {
    "dfl-tracking-matcha-fadnet": ("dfl", "--algo", "tracking", "--overlay", "matcha", "--model", "fadnet"),
    "sfl-scaffold": ("sfl", "--algo", "scaffold"),
    "sfl-fedprox-star": ("sfl", "--algo", "fedprox", "--codec", "stc"),
}


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_each_method_family_over_zenoh_matches_the_in_memory_run(triangle, tmp_path, family):
    """The same seed ends on the same backbones over real Zenoh processes as on the memory bus;
    SCAFFOLD's control variates and the tracker travel in the same messages (about twice the
    backbone's bytes)."""
    mode, *flags = FAMILIES[family]
    args = _triangle_args(triangle, tmp_path / "zenoh", mode)
    for flag, value in zip(["--rounds", *flags[::2]], ["2", *flags[1::2]]):
        if flag in args:
            args[args.index(flag) + 1] = value
        else:
            args += [flag, value]
    result = fedcdl(*args)
    assert result.returncode == 0, result.stdout + result.stderr
    z = summary_of(tmp_path / "zenoh")
    m = memory_twin(tmp_path / "zenoh", tmp_path / "memory")
    assert len(z["backbone_hashes"]) == 3
    assert z["backbone_hashes"] == m["backbone_hashes"]
    assert z["global_hash"] == m["global_hash"] and z["rmse"] == m["rmse"]
    assert z["missed_rounds_by_silo"] == {}
    rows = records(tmp_path / "zenoh", "silo-0")
    assert [r["round"] for r in rows] == [0, 1]
    if family in ("sfl-scaffold", "dfl-tracking-matcha-fadnet"):
        assert z["bytes_per_round"]["silo_tx"] > 8 * (z["exchanged_floats"] // 2 - 1000)  # model + extra, float32
    if family == "sfl-fedprox-star":  # STAR sends a sparse update: far fewer bytes than the model
        assert z["bytes_per_round"]["silo_tx"] < z["exchanged_floats"]  # under a byte a float, raw is four


def test_fedcdl_run_without_a_bus_starts_one_process_per_silo(triangle, tmp_path):
    """The default: every silo and the coordinator its own OS process over Zenoh."""
    gml, data = triangle
    out = tmp_path / "default"
    done = fedcdl("run", "--mode", "dfl", "--algo", "plain", "--topology", str(gml), "--data", str(data),
                  "--rounds", "1", "--batch-size", "8", "--out", str(out))
    assert done.returncode == 0, done.stdout + done.stderr
    summary = summary_of(out)
    assert summary["bus"] == "zenoh" and set(summary["processes"]) == {"coordinator", "silo-0", "silo-1", "silo-2"}
