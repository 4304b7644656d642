"""The Ray launcher's file handling on real files, without a cluster: what a node receives,
what it sends back, and that an archive cannot write outside the run directory."""

from __future__ import annotations

import io
import tarfile

import pytest

from fedcdl.launch.ray_launcher import NodeAgent, dataset_manifest, tar_bytes, untar_bytes
from fedcdl.runtime.rundir import RunDir
from fedcdl.runtime.settings import RunConfig


def test_an_archive_with_a_path_out_of_the_run_directory_is_refused(tmp_path):
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w") as tar:
        info = tarfile.TarInfo("../escaped")
        info.size = 2
        tar.addfile(info, io.BytesIO(b"hi"))
    with pytest.raises(tarfile.OutsideDestinationError):
        untar_bytes(buffer.getvalue(), tmp_path / "run")
    assert not (tmp_path / "escaped").exists()


def test_a_node_without_the_dataset_gets_it_and_sends_back_only_what_its_processes_wrote(tmp_path, monkeypatch):
    data = tmp_path / "data"
    (data / "silo_0").mkdir(parents=True)
    (data / "silo_0" / "frames.npy").write_bytes(b"\x00" * 100)
    (data / "meta.json").write_text("{}")
    driver = RunDir(tmp_path / "driver").create()
    RunConfig(silos=1, data=str(data.resolve())).validate().save(driver.config)
    driver.write_secret()
    monkeypatch.setenv("FEDCDL_RAY_WORKDIR", str(tmp_path / "node"))
    agent = NodeAgent("run-x")
    assert agent.root.parent == tmp_path / "node"
    assert not agent.has_dataset(str(tmp_path / "elsewhere"), dataset_manifest(data))
    agent.receive(tar_bytes(driver.root, ["config.toml", "secret"]), dataset=tar_bytes(data))
    local = RunConfig.load(agent.layout.config)
    assert local.data == str(agent.root / "dataset") and agent.has_dataset(local.data, dataset_manifest(data))
    assert agent.layout.read_secret() == driver.read_secret()  # still 0600, same key
    agent.layout.create()
    agent.layout.silo_records(0).write_text('{"round": 0}\n')
    (agent.root / "logs" / "silo-0.log").write_text("trained\n")
    assert agent.poll()["appends"] == {"records/silo-0.jsonl": (0, b'{"round": 0}\n')}
    assert agent.poll()["appends"] == {}  # streamed once
    # packed on the node's disk and sent in pieces, as the driver fetches it
    size = agent.pack()
    names = untar_bytes(b"".join(agent.chunk(offset, 100) for offset in range(0, size, 100)), tmp_path / "back")
    assert sorted(names) == ["logs/silo-0.log", "records/silo-0.jsonl"]
    (agent.root / "checkpoints").mkdir()
    (agent.root / "checkpoints" / "big.safetensors").write_bytes(bytes(range(256)) * 300)
    size = agent.pack()
    pieces = b"".join(agent.chunk(offset, 1000) for offset in range(0, size, 1000))
    assert len(pieces) == size and sorted(untar_bytes(pieces, tmp_path / "pieces")) == \
        ["checkpoints/big.safetensors", "logs/silo-0.log", "records/silo-0.jsonl"]
    assert (tmp_path / "pieces" / "checkpoints" / "big.safetensors").read_bytes() == bytes(range(256)) * 300
    agent.cleanup()
    assert not agent.root.exists() and list((tmp_path / "node").iterdir()) == []  # the archive too


def test_a_resumed_node_streams_only_what_the_driver_lacks(tmp_path, monkeypatch):
    """Records shipped for a resume are not sent back; a role that rewrites its records
    (truncating the rounds it replays) has them sent again from the start, and the driver's
    copy is cut there."""
    from fedcdl.launch.ray_launcher import _write_at
    from fedcdl.runtime.records import truncate_records

    driver = RunDir(tmp_path / "driver").create()
    rows = "".join(f'{{"round": {k}}}\n' for k in range(3))
    driver.silo_records(0).write_text(rows)
    monkeypatch.setenv("FEDCDL_RAY_WORKDIR", str(tmp_path / "node"))
    agent = NodeAgent("run-y")
    agent.receive(tar_bytes(driver.root, ["records/silo-0.jsonl"]))
    assert agent.poll()["appends"] == {}
    truncate_records(agent.layout.silo_records(0), 1)  # resumed after round 0
    with open(agent.layout.silo_records(0), "a") as handle:
        handle.write('{"round": 1, "again": true}\n')
    appends = agent.poll()["appends"]
    assert appends == {"records/silo-0.jsonl": (0, b'{"round": 0}\n{"round": 1, "again": true}\n')}
    _write_at(driver.silo_records(0), *appends["records/silo-0.jsonl"])
    assert driver.silo_records(0).read_bytes() == agent.layout.silo_records(0).read_bytes()
    with open(agent.layout.silo_records(0), "a") as handle:
        handle.write('{"round": 2}\n')
    offset, chunk = agent.poll()["appends"]["records/silo-0.jsonl"]
    _write_at(driver.silo_records(0), offset, chunk)
    assert driver.silo_records(0).read_bytes() == agent.layout.silo_records(0).read_bytes()
