"""Local-step settings ([train] precision, memory_format): determinism, numerics, the wire.

Runs are in-process memory-bus runs on TEST DATA (random frames); the Zenoh test launches
real processes (3 silos + coordinator) and compares with the in-memory run.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from torch import nn

from fedcdl.launch.engine import run_memory
from runs_support import fedcdl, run_args, summary_of
from fedcdl.runtime.rundir import RunDir
from fedcdl.runtime.settings import ConfigError, RunConfig, TrainConfig
from fedcdl.learn import precision
from fedcdl.learn.learner import LocalLearner, state_arrays, tensor_specs

SETTINGS = [("fp32", "channels_last"), ("fp32", "contiguous"), ("bf16", "channels_last"), ("bf16", "contiguous")]
BF16_RUNS = precision.bf16_support("cpu").usable


def _config(precision_: str, memory_format: str, algo: str = "cdl", seed: int = 0, rounds: int = 2) -> RunConfig:
    train = TrainConfig(batch_size=8, precision=precision_, memory_format=memory_format)
    return RunConfig(run_id=f"t-{precision_}-{memory_format}", mode="dfl", algo=algo, topology="gaia",
                     overlay="ring", silos=11, rounds=rounds, seed=seed, train=train).validate()


def _learner(toy, precision_: str, memory_format: str, model: str = "dronet", algo: str = "cdl") -> LocalLearner:
    config = dataclasses.replace(_config(precision_, memory_format, algo), model=model)
    return LocalLearner(config, toy(n=48, size=64, seed=3), 64, silo_id=2)


@pytest.mark.parametrize("precision_,memory_format", SETTINGS)
def test_same_seed_gives_bit_identical_weights_for_each_setting(tmp_path, toy_dataset, precision_, memory_format):
    config = _config(precision_, memory_format)
    if precision_ == "bf16" and not BF16_RUNS:  # a CPU without any bf16: refused, naming the key
        with pytest.raises(ConfigError, match=r"\[train\] precision"):
            LocalLearner(config, toy_dataset(silos=1).train(0), 32)
        return
    ds = toy_dataset(silos=11, per_silo=16, size=32)
    summaries = []
    for name in ("a", "b"):
        run_dir = RunDir(tmp_path / name).create()
        config.save(run_dir.config)
        summaries.append(run_memory(config, run_dir, dataset=ds))
    a, b = summaries
    assert len(set(a["backbone_hashes"].values())) == 11
    assert a["backbone_hashes"] == b["backbone_hashes"] and a["global_hash"] == b["global_hash"]
    assert a["rmse"] == b["rmse"]
    assert RunConfig.load(tmp_path / "a" / "config.toml").train.precision == precision_


@pytest.mark.parametrize("model", ["dronet", "fadnet"])
def test_channels_last_and_contiguous_agree_within_float_tolerance(toy, model):
    """Different kernels, same fp32 arithmetic: after six CDL steps the two runs' weights
    differ by 1e-4 of how far training moved them (measured 1e-4; bf16 gives 3e-2). Single
    entries can differ by up to lr: conv biases ahead of a BN get pure rounding noise as
    gradient, which Adam turns into steps of lr."""
    start = state_arrays(_learner(toy, "fp32", "contiguous", model).backbone)
    learners = {fmt: _learner(toy, "fp32", fmt, model) for fmt in ("contiguous", "channels_last")}
    for learner in learners.values():
        for round_k in range(3):
            learner.train_round(round_k, steps=2)
    nchw, nhwc = (learners[f].backbone_arrays() for f in ("contiguous", "channels_last"))
    moved = np.sqrt(sum(np.sum((nchw[n] - start[n]) ** 2, dtype=np.float64) for n in start))
    gap = np.sqrt(sum(np.sum((nchw[n] - nhwc[n]) ** 2, dtype=np.float64) for n in start))
    assert moved > 1e-2
    assert gap < 1e-3 * moved, (gap, moved)
    assert max(float(np.max(np.abs(nchw[n] - nhwc[n]))) for n in start) <= 6 * 2 * 1e-3  # 6 steps of lr, twice


def test_the_wire_state_is_contiguous_fp32_in_the_same_names_and_shapes_whatever_the_layout(toy):
    arrays = {}
    for precision_, fmt in SETTINGS:
        if precision_ == "bf16" and not BF16_RUNS:
            continue
        learner = _learner(toy, precision_, fmt)
        learner.train_round(0)
        learner.train_round(1)
        if fmt == "channels_last":
            assert learner.backbone.stage1.conv1.weight.is_contiguous(memory_format=torch.channels_last)
            assert not learner.backbone.stage1.conv1.weight.is_contiguous()
        state = learner.backbone_arrays()
        assert all(a.dtype == np.float32 and a.flags.c_contiguous for a in state.values())
        assert {n: ("float32", a.shape) for n, a in state.items()} == tensor_specs(learner.backbone)
        # what arrives (C-order, like a decoded message) loads back into the model's layout, bit for bit
        learner.load_backbone({n: a.copy() for n, a in state.items()})
        assert all(np.array_equal(a, state[n]) for n, a in learner.backbone_arrays().items())
        arrays[(precision_, fmt)] = {n: a.shape for n, a in state.items()}
    assert len({tuple(sorted(v.items())) for v in arrays.values()}) == 1


def test_bf16_runs_the_forward_only_loss_optimizer_state_and_weights_stay_fp32(toy):
    if not BF16_RUNS:
        with pytest.raises(ConfigError, match=r"\[train\] precision"):
            _learner(toy, "bf16", "channels_last")
        return
    fp32, bf16 = _learner(toy, "fp32", "channels_last"), _learner(toy, "bf16", "channels_last")
    images, labels = bf16._batch()
    fp32.backbone.eval(), bf16.backbone.eval()  # no dropout: the two forwards see the same units
    with torch.no_grad():
        bf16.backbone.head.weight.normal_(0, 0.01)  # a non-zero head, so outputs carry the trunk's rounding
        fp32.backbone.head.weight.copy_(bf16.backbone.head.weight)
        out_bf16 = bf16.forward(bf16.backbone, images)
        out_fp32 = fp32.forward(fp32.backbone, images)
    assert out_bf16.dtype == torch.float32
    assert not torch.equal(out_bf16, out_fp32)  # the forward really ran in bf16 ...
    torch.testing.assert_close(out_bf16, out_fp32, rtol=0.05, atol=0.02)  # ... and close to fp32
    bf16.train_round(0)
    bf16.train_round(1)
    assert bf16.backbone.training
    for module, opt in ((bf16.backbone, bf16.backbone_opt), (bf16.sub_network, bf16.sub_opt)):
        assert all(p.dtype == torch.float32 for p in module.parameters())
        assert all(b.dtype in (torch.float32, torch.int64) for b in module.buffers())
        for slots in opt.state.values():
            assert all(v.dtype == torch.float32 for v in slots.values())


def test_models_without_convolutions_and_batches_are_left_as_they_are():
    mlp = nn.Sequential(nn.Flatten(), nn.Linear(16, 1))
    before = [p.stride() for p in mlp.parameters()]
    assert precision.prepare_model(mlp, "channels_last") is mlp
    assert [p.stride() for p in mlp.parameters()] == before
    assert precision.memory_format_of(mlp) is torch.contiguous_format
    batch = torch.zeros(2, 3, 4, 4)
    assert precision.prepare_batch(batch, precision.memory_format_of(mlp)) is batch
    assert precision.prepare_batch(batch, torch.channels_last).is_contiguous(memory_format=torch.channels_last)
    flat = torch.zeros(2, 16)
    assert precision.prepare_batch(flat, torch.channels_last) is flat


@pytest.mark.parametrize("key,value", [("precision", "fp16"), ("memory_format", "nhwc")])
def test_bad_settings_name_the_key(key, value):
    with pytest.raises(ConfigError, match=rf"\[train\] {key}: '{value}' is not one of"):
        RunConfig.from_dict({"train": {key: value}})
    with pytest.raises(ConfigError, match=rf"\[train\] {key}"):
        precision.check_precision(value) if key == "precision" else precision.prepare_model(nn.Conv2d(2, 2, 3), value)


def test_bf16_where_no_device_supports_it_is_refused_naming_the_key():
    cuda_bf16 = torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    assert precision.bf16_support("cuda").usable == cuda_bf16
    if cuda_bf16:
        precision.check_precision("bf16", "cuda")
    else:
        with pytest.raises(ConfigError, match=r"\[train\] precision: 'bf16' cannot run on cuda"):
            precision.check_precision("bf16", "cuda")
    precision.check_precision("fp32", "cuda")


def test_cpu_support_follows_the_flags():
    flags = precision.cpu_flags()
    support = precision.bf16_support("cpu")
    if {"avx512_bf16", "amx_bf16"} & flags:
        assert support.kind == "native"
    elif "avx512f" not in flags:
        assert support.kind in ("none", "native")
    else:
        assert support.kind in ("emulated", "native")


def test_run_flags_override_the_config_file_and_default_to_it(tmp_path):
    from fedcdl.cli.common import given_settings, run_settings

    base = dataclasses.replace(RunConfig(), train=TrainConfig(memory_format="contiguous")).validate()
    base.save(tmp_path / "base.toml")
    kept = run_settings(tmp_path / "base.toml", given_settings({"bus": "memory"}))
    assert (kept.train.precision, kept.train.memory_format) == ("fp32", "contiguous")
    changed = run_settings(tmp_path / "base.toml", given_settings({"memory_format": "channels_last", "precision": "fp32"}))
    assert changed.train.memory_format == "channels_last"
    with pytest.raises(ConfigError, match=r"\[train\] precision: 'fp16'"):
        run_settings(None, given_settings({"precision": "fp16"}))
    assert RunConfig().train.memory_format == "channels_last" and RunConfig().train.precision == "fp32"
    result = fedcdl("run", "--precision", "fp16", "--bus", "memory", "--rounds", "1", "--out", str(tmp_path / "run"))
    assert result.returncode == 2  # a usage error: the option's choices refuse it, nothing created
    assert "Invalid value for '--precision'" in result.stderr and "'fp16' is not one of" in result.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.slow  # ~40 s each; the bus is covered by test_zenoh_runs, the arithmetic by the memory runs above
@pytest.mark.parametrize("precision_,memory_format", [("fp32", "contiguous"), ("bf16", "channels_last")])
def test_zenoh_run_matches_the_in_memory_run_for_the_non_default_settings(triangle, tmp_path, precision_,
                                                                           memory_format):
    """The default (fp32, channels_last) is covered by test_zenoh_runs on Gaia."""
    gml, data = triangle
    runs = {}
    for bus in ("zenoh", "memory"):
        args = run_args(data, tmp_path / bus, "dfl", bus, "--precision", precision_, "--memory-format", memory_format)
        args[args.index("--topology") + 1] = str(gml)
        result = fedcdl(*args)
        if precision_ == "bf16" and not BF16_RUNS:
            assert result.returncode != 0 and "[train] precision" in result.stdout + result.stderr
            return
        assert result.returncode == 0, result.stdout + result.stderr
        runs[bus] = summary_of(tmp_path / bus)
    assert len(runs["zenoh"]["backbone_hashes"]) == 3
    assert runs["zenoh"]["backbone_hashes"] == runs["memory"]["backbone_hashes"]
    assert runs["zenoh"]["rmse"] == runs["memory"]["rmse"]
    saved = RunConfig.load(tmp_path / "zenoh" / "config.toml").train
    assert (saved.precision, saved.memory_format) == (precision_, memory_format)


def test_configure_torch_makes_kernels_deterministic_without_importing_dynamo():
    """Deterministic kernels are what the bus-equals-memory hashes rest on; the flag is set without
    torch.use_deterministic_algorithms' import of torch._inductor/_dynamo (2.8 s of CPU in every
    coordinator process, which never builds an optimiser that would import it anyway)."""
    import subprocess
    import sys

    import torch

    assert torch.are_deterministic_algorithms_enabled() and not torch.is_deterministic_algorithms_warn_only_enabled()
    probe = ("import sys, torch; from fedcdl.learn.learner import configure_torch; configure_torch(); "
             "print(torch.are_deterministic_algorithms_enabled(), 'torch._dynamo' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert out.stdout.split() == ["True", "False"], out.stdout + out.stderr
