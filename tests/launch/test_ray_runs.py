"""Runs on a Ray cluster: `fedcdl run --launcher ray` on a several-node `ray.cluster_utils.Cluster`.

Each node is its own raylet (on this host); every silo is its own OS process, started by
its node's agent, over real Zenoh sessions on explicit endpoints. The run directory on the
driver's side is checked as a user would read it: placement.json, summary.json, records.
"""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import psutil
import pytest
from ray.cluster_utils import Cluster  # the test extra has ray (fedcdl[ray] for users)

from runs_support import ROUNDS, Launched, fedcdl, memory_twin, records, run_args, summary_of, wait_for

pytestmark = pytest.mark.process  # real fedcdl processes over real Zenoh, placed by real raylets


def start_cluster(nodes: int, workdir: Path, cpus_per_node: int = 4):
    """A head node and ``nodes - 1`` workers, each its own raylet; the caller shuts it down.
    The nodes' agents keep their node-local run directories under ``workdir``."""
    import os

    before = os.environ.get("FEDCDL_RAY_WORKDIR")
    os.environ["FEDCDL_RAY_WORKDIR"] = str(workdir)  # the raylets, so their workers, inherit it
    try:
        cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": cpus_per_node, "include_dashboard": False})
        try:
            for _ in range(nodes - 1):
                cluster.add_node(num_cpus=cpus_per_node)
            cluster.wait_for_nodes()
        except BaseException:
            cluster.shutdown()
            raise
    finally:
        if before is None:
            del os.environ["FEDCDL_RAY_WORKDIR"]
        else:
            os.environ["FEDCDL_RAY_WORKDIR"] = before
    return cluster


def ray_args(data: Path, out: Path, address: str, *extra: str) -> list[str]:
    return run_args(data, out, "dfl", "zenoh", "--launcher", "ray", "--ray-address", address, *extra)


def assert_no_process_left(out: Path, timeout: float = 30.0) -> None:
    """Every process the run named in pids.json (silos, coordinator, node agents) is gone."""
    pids = {name: pid for name, pid in json.loads((out / "pids.json").read_text()).items() if name != "launcher"}

    def gone() -> bool:
        return not [pid for pid in pids.values() if psutil.pid_exists(pid) and
                    psutil.Process(pid).status() != psutil.STATUS_ZOMBIE]
    wait_for(gone, timeout, f"the run's processes {pids} to end")


def test_ray_run_spreads_the_silos_and_matches_the_in_memory_run(gaia_tiny, tmp_path):
    """11 silos of Gaia on 3 nodes: every node runs silos, the run directory is whole on the
    driver's side (each silo's records, log, backbone, checkpoint), and the backbones are the
    in-memory run's of the same seed."""
    cluster = start_cluster(3, tmp_path / "nodes")
    try:
        out = tmp_path / "ray"
        result = fedcdl(*ray_args(gaia_tiny, out, cluster.address), timeout=240)
        assert result.returncode == 0, result.stdout + result.stderr
        placement = json.loads((out / "placement.json").read_text())
        silo_nodes = {fact["node_id"] for name, fact in placement["processes"].items() if name.startswith("silo-")}
        assert len(silo_nodes) >= 3 and placement["strategy"] == "SPREAD"
        assert set(placement["processes"]) == {"coordinator", *(f"silo-{i}" for i in range(11))}
        assert len(list((out / "logs").glob("forkserver-*.log"))) == len(placement["nodes"])  # one a node
        # at the launcher's niceness, not the 15 of Ray's workers (root may lower it; others keep 15 and are told)
        nice = {fact["nice"] for fact in placement["processes"].values()}
        assert nice == {os.nice(0)} if os.geteuid() == 0 else nice <= {os.nice(0), 15}, nice
        z = summary_of(out)
        assert z["status"] == "complete" and z["failed"] == {}
        assert len(z["backbone_hashes"]) == 11 and len(set(z["backbone_hashes"].values())) == 11
        for i in range(11):
            assert [r["round"] for r in records(out, f"silo-{i}")] == list(range(ROUNDS))
            assert (out / "logs" / f"silo-{i}.log").stat().st_size > 0
            assert (out / "backbones" / f"silo-{i}.safetensors").exists()
            assert list((out / "checkpoints" / f"silo-{i}").glob("*.safetensors"))
        assert_no_process_left(out)
        assert list((tmp_path / "nodes").iterdir()) == []  # every node's copy removed once its files came back
        m = memory_twin(out, tmp_path / "memory")
        assert z["backbone_hashes"] == m["backbone_hashes"]
        assert z["rmse"] == m["rmse"]
    finally:
        cluster.shutdown()


def test_a_node_that_dies_takes_its_silos_and_the_run_goes_on_degraded(gaia_tiny, tmp_path):
    """A worker node removed mid-run (its raylet and everything on it gone): the run ends
    degraded, naming exactly that node's silos, and leaves no process behind."""
    cluster = start_cluster(3, tmp_path / "nodes")
    try:
        out = tmp_path / "ray"
        args = ray_args(gaia_tiny, out, cluster.address, "--deadline", "30")
        args[args.index("--rounds") + 1] = "8"
        run = Launched(args, tmp_path / "run.out")
        wait_for(lambda: (out / "placement.json").exists() or run.poll() is not None, 180, "the placement")
        assert run.poll() is None, run.output.read_text()
        placement = json.loads((out / "placement.json").read_text())
        coordinator_node = placement["processes"]["coordinator"]["node_id"]
        victim = next(node for node in cluster.worker_nodes if node.node_id != coordinator_node)
        lost = sorted(placement["nodes"][victim.node_id]["processes"])
        assert lost and all(name.startswith("silo-") for name in lost)
        wait_for(lambda: len(records(out, "coordinator", torn_last_ok=True)) >= 1 or run.poll() is not None,
                 180, "round 0")
        assert run.poll() is None, run.output.read_text()
        cluster.remove_node(victim)
        run.wait(timeout=240)
        text = run.output.read_text()
        assert run.returncode == 1, text
        z = summary_of(out)
        assert z["status"] == "degraded", text
        assert sorted(z["failed"]) == lost and set(z["failed"].values()) == {"node lost"}
        assert z["processes"]["coordinator"] == "finished"
        assert len(z["backbone_hashes"]) == 11 - len(lost)
        assert_no_process_left(out)
    finally:
        cluster.shutdown()


@pytest.mark.slow  # two runs and a twin: minutes on a shared 2-core machine; run with -m slow
def test_a_stopped_ray_run_leaves_no_process_and_resumes_on_the_cluster(gaia_tiny, tmp_path):
    """SIGTERM to the driver mid-run stops every process on every node and still brings the
    files back; `--resume --launcher ray` then finishes the run from the silos' checkpoints,
    on the weights of the uninterrupted in-memory run."""
    cluster = start_cluster(2, tmp_path / "nodes")
    try:
        out = tmp_path / "ray"
        args = ray_args(gaia_tiny, out, cluster.address, "--checkpoint-every", "1")
        args[args.index("--rounds") + 1] = "5"
        run = Launched(args, tmp_path / "run.out")
        wait_for(lambda: len(records(out, "coordinator", torn_last_ok=True)) >= 2 or run.poll() is not None,
                 240, "round 1")
        assert run.poll() is None, run.output.read_text()
        run.send_signal(signal.SIGTERM)
        assert run.wait(timeout=120) == 128 + signal.SIGTERM, run.output.read_text()
        assert_no_process_left(out)
        assert all(list((out / "checkpoints" / f"silo-{i}").glob("*.safetensors")) for i in range(11))
        resumed = fedcdl("run", "--resume", str(out), "--launcher", "ray", "--ray-address", cluster.address,
                         timeout=240)
        assert resumed.returncode == 0, resumed.stdout + resumed.stderr
        z = summary_of(out)
        assert z["status"] == "complete" and len(z["backbone_hashes"]) == 11
        assert [r["round"] for r in records(out, "coordinator")] == list(range(5))
        assert_no_process_left(out)
        m = memory_twin(out, tmp_path / "memory")
        assert z["backbone_hashes"] == m["backbone_hashes"]
    finally:
        cluster.shutdown()
