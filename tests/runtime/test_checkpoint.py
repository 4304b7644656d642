"""Checkpoints: bit-identical continuation, atomic files, corrupt files fall back."""

import pytest
import torch

from fedcdl.learn.aggregate import state_hash
from fedcdl.runtime.checkpoint import CheckpointError, list_checkpoints, load_checkpoint, load_latest, save_checkpoint
from fedcdl.runtime.settings import RunConfig, TrainConfig
from fedcdl.learn.learner import LocalLearner


def _learner(toy, algo="cdl"):
    cfg = RunConfig(algo=algo, train=TrainConfig(batch_size=8)).validate()
    return LocalLearner(cfg, toy(24, 32), image_size=32)


@pytest.mark.parametrize("algo", ["cdl", "fedprox", "plain"])
def test_resumed_learner_continues_bit_identically(toy, tmp_path, algo):
    straight = _learner(toy, algo)
    for k in range(4):
        straight.train_round(k)
    first = _learner(toy, algo)
    for k in range(2):
        first.train_round(k)
    tensors, meta = first.checkpoint_state()
    save_checkpoint(tmp_path, 1, tensors, meta)
    resumed = _learner(toy, algo)
    ckpt = load_latest(tmp_path)
    assert ckpt is not None and ckpt.round == 1
    resumed.restore_state(ckpt.tensors, ckpt.meta)
    for k in range(2, 4):
        resumed.train_round(k)
    assert state_hash(resumed.backbone_arrays()) == state_hash(straight.backbone_arrays())


def test_only_the_two_newest_are_kept(tmp_path):
    for k in range(5):
        save_checkpoint(tmp_path, k, {"w": torch.full((3,), float(k))}, {"k": k})
    assert [p.name for p in list_checkpoints(tmp_path)] == ["round-000004.safetensors", "round-000003.safetensors"]
    assert not list(tmp_path.glob("*.tmp"))


def test_truncated_or_flipped_checkpoint_is_reported_and_the_previous_used(tmp_path, caplog):
    save_checkpoint(tmp_path, 1, {"w": torch.ones(1000)}, {})
    newest = save_checkpoint(tmp_path, 2, {"w": torch.full((1000,), 2.0)}, {})
    data = bytearray(newest.read_bytes())
    data[-10] ^= 0xFF
    newest.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        load_checkpoint(newest)
    ckpt = load_latest(tmp_path)
    assert ckpt.round == 1 and "falling back" in caplog.text
    newest.write_bytes(bytes(data[:50]))
    with pytest.raises(CheckpointError, match="unreadable"):
        load_checkpoint(newest)
    assert load_latest(tmp_path).round == 1


def test_checkpoint_for_another_objective_is_refused(toy, tmp_path):
    tensors, meta = _learner(toy, "plain").checkpoint_state()
    with pytest.raises(ValueError, match="objective"):
        _learner(toy, "cdl").restore_state(tensors, meta)


def test_another_runs_checkpoints_are_neither_pruned_nor_loaded(tmp_path):
    """An older run's round-7 files sort newer than this run's round 2: they must not push
    this run's checkpoints out, and a resume must never load them."""
    for k in (6, 7):
        save_checkpoint(tmp_path, k, {"w": torch.full((3,), -1.0)}, {"run_id": "older"})
    for k in range(3):
        save_checkpoint(tmp_path, k, {"w": torch.full((3,), float(k))}, {"run_id": "mine"})
    names = [p.name for p in list_checkpoints(tmp_path)]
    assert names == ["round-000007.safetensors", "round-000006.safetensors",
                     "round-000002.safetensors", "round-000001.safetensors"]
    mine = load_latest(tmp_path, run_id="mine")
    assert mine.round == 2 and float(mine.tensors["w"][0]) == 2.0
    assert load_latest(tmp_path, run_id="third") is None
    from fedcdl.runtime.checkpoint import available_rounds

    assert available_rounds(tmp_path, "mine") == {1, 2} and available_rounds(tmp_path, "older") == {6, 7}


def test_a_half_written_checkpoint_left_by_a_kill_does_not_survive_the_next_save_or_load(tmp_path):
    """kill -9 mid-write leaves the temporary of an atomic write; the next save (or a restore)
    removes it, and it is never taken for a checkpoint."""
    from fedcdl.runtime.checkpoint import list_checkpoints, load_latest, save_checkpoint

    stale = tmp_path / ".round-000003.safetensors.k1ll3d.tmp"
    stale.write_bytes(b"half a checkpoint")
    assert load_latest(tmp_path) is None and not stale.exists()
    stale.write_bytes(b"half a checkpoint")
    save_checkpoint(tmp_path, 4, {"w": torch.zeros(2)}, {"run_id": "r"})
    assert not stale.exists() and [p.name for p in list_checkpoints(tmp_path)] == ["round-000004.safetensors"]
    assert [p.name for p in tmp_path.iterdir()] == ["round-000004.safetensors"]


def _mixed_state() -> dict[str, torch.Tensor]:
    """Every dtype a role's state holds, a scalar, an empty tensor and a channels_last weight."""
    g = torch.Generator().manual_seed(3)
    return {"conv.weight": torch.randn(4, 3, 3, 3, generator=g).to(memory_format=torch.channels_last),
            "opt.exp_avg": torch.randn(7, generator=g, dtype=torch.float64),
            "bn.num_batches_tracked": torch.tensor(12, dtype=torch.int64),
            "rng": torch.randint(0, 256, (5,), generator=g, dtype=torch.uint8),
            "mask": torch.tensor([True, False, True]),
            "half": torch.randn(3, generator=g).to(torch.bfloat16),
            "codes": torch.tensor([-3, 4], dtype=torch.int32),
            "none": torch.zeros(0, 4)}


def test_the_files_it_lays_out_are_safetensors_with_every_dtype_and_layout(tmp_path):
    from safetensors import safe_open

    state = _mixed_state()
    path = save_checkpoint(tmp_path, 3, state, {"run_id": "r", "silo": 1})
    with safe_open(str(path), framework="pt") as handle:  # safetensors' own reader validates the layout
        assert set(handle.keys()) == set(state) and handle.metadata()["round"] == "3"
        for name, value in state.items():
            read = handle.get_tensor(name)
            assert read.dtype == value.dtype and read.shape == value.shape and torch.equal(read, value.contiguous())
    loaded = load_checkpoint(path)  # the checksum too
    assert loaded.round == 3 and loaded.meta == {"run_id": "r", "silo": 1}
    assert all(torch.equal(loaded.tensors[name], value) for name, value in state.items())


def test_a_checkpoint_of_the_previous_writer_still_loads_and_counts_as_its_runs(tmp_path):
    """Files written through safetensors.torch.save (every checkpoint before the writer here) have
    the same header and checksum: a resume reads them, and pruning knows their run."""
    import json

    from safetensors.torch import save

    from fedcdl.runtime.checkpoint import FORMAT, _digest

    state = {name: value.contiguous() for name, value in _mixed_state().items()}
    header = {"format": FORMAT, "round": "2", "sha256": _digest(state), "meta": json.dumps({"run_id": "r"})}
    (tmp_path / "round-000002.safetensors").write_bytes(save(state, metadata=header))
    for k in (3, 4):
        save_checkpoint(tmp_path, k, state, {"run_id": "r"})
    assert [p.name for p in list_checkpoints(tmp_path)] == ["round-000004.safetensors", "round-000003.safetensors"]
    (tmp_path / "round-000002.safetensors").write_bytes(save(state, metadata=header))
    (tmp_path / "round-000003.safetensors").unlink()
    (tmp_path / "round-000004.safetensors").unlink()
    old = load_latest(tmp_path, run_id="r")
    assert old.round == 2 and all(torch.equal(old.tensors[n], v) for n, v in state.items())


def test_a_header_that_claims_to_be_huge_is_not_read_as_a_run(tmp_path):
    from fedcdl.runtime.checkpoint import _run_of

    path = save_checkpoint(tmp_path, 1, {"w": torch.ones(3)}, {"run_id": "r"})
    assert _run_of(path) == "r"
    data = bytearray(path.read_bytes())
    data[:8] = (2**62).to_bytes(8, "little")
    path.write_bytes(bytes(data))
    assert _run_of(path) is None
    with pytest.raises(CheckpointError, match="unreadable"):
        load_checkpoint(path)


def test_the_checkpoint_bench_runs_both_writers_and_checks_them_against_each_other(tmp_path):
    """bench/bench_checkpoint.py: a short pass over both writers, its files loaded back equal."""
    import subprocess
    import sys
    from pathlib import Path

    bench = Path(__file__).resolve().parents[2] / "bench" / "bench_checkpoint.py"
    done = subprocess.run([sys.executable, str(bench), "--saves", "3", "--algos", "plain", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "old/new CPU" in done.stdout and "same tensors loaded back: True" in done.stdout
    assert sorted(p.name for p in (tmp_path / "plain" / "new").iterdir()) == \
        ["round-000001.safetensors", "round-000002.safetensors"]
