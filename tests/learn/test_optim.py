"""learn/optim.py: Adam and SGD give torch.optim's numbers bit for bit, read and write its state
form, and train a silo without importing torch._dynamo."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch
from torch import nn

from fedcdl.learn import optim


def _net(seed: int) -> nn.Module:
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Conv2d(1, 4, 3), nn.BatchNorm2d(4), nn.ReLU(), nn.Flatten(), nn.Linear(4 * 6 * 6, 1))
    return net.to(memory_format=torch.channels_last)


def _steps(net: nn.Module, opt, steps: int, seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        x = torch.randn(5, 1, 8, 8, generator=gen).to(memory_format=torch.channels_last)
        y = torch.randn(5, 1, generator=gen)
        opt.zero_grad(set_to_none=True)
        nn.functional.mse_loss(net(x), y).backward()
        opt.step()


def _same(a: nn.Module, b: nn.Module) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True))


@pytest.mark.parametrize(("ours", "theirs", "kwargs"), [
    (optim.Adam, torch.optim.Adam, {"lr": 1e-3}),
    (optim.Adam, torch.optim.Adam, {"lr": 3e-2, "weight_decay": 1e-2}),
    (optim.SGD, torch.optim.SGD, {"lr": 5e-2}),
    (optim.SGD, torch.optim.SGD, {"lr": 5e-2, "weight_decay": 1e-3}),
    (optim.SGD, torch.optim.SGD, {"lr": 2e-2, "momentum": 0.9}),
    (optim.SGD, torch.optim.SGD, {"lr": 2e-2, "momentum": 0.5, "weight_decay": 1e-3}),
])
def test_the_updates_are_torch_optims_bit_for_bit(ours, theirs, kwargs):
    a, b = _net(0), _net(0)
    opt_a, opt_b = ours(a.parameters(), **kwargs), theirs(b.parameters(), **kwargs)
    _steps(a, opt_a, 25, seed=1)
    _steps(b, opt_b, 25, seed=1)
    assert _same(a, b)
    assert not _same(a, _net(0))  # it did train
    mine, torchs = opt_a.state_dict(), opt_b.state_dict()
    assert mine["param_groups"][0] == torchs["param_groups"][0]
    for index, slots in torchs["state"].items():
        for name, value in slots.items():
            if value is not None:
                assert torch.equal(mine["state"][index][name], value), (index, name)


def test_a_state_saved_by_torch_optim_continues_bit_identically():
    """A checkpoint written while fedcdl used torch.optim (its state_dict) resumes the same run."""
    a, b = _net(2), _net(2)
    opt_a, opt_b = torch.optim.Adam(a.parameters(), lr=1e-2), torch.optim.Adam(b.parameters(), lr=1e-2)
    _steps(a, opt_a, 7, seed=3)
    _steps(b, opt_b, 7, seed=3)
    resumed = optim.Adam(b.parameters(), lr=1e-2)
    resumed.load_state_dict(opt_b.state_dict())
    _steps(a, opt_a, 9, seed=4)
    _steps(b, resumed, 9, seed=4)
    assert _same(a, b)


def test_a_state_of_another_shape_or_setting_is_refused():
    net = _net(0)
    opt = optim.Adam(net.parameters(), lr=1e-3)
    _steps(net, opt, 1, seed=0)
    saved = opt.state_dict()
    fewer = optim.Adam(list(net.parameters())[:-1], lr=1e-3)
    with pytest.raises(ValueError, match="parameters"):
        fewer.load_state_dict(saved)
    odd = {"state": saved["state"], "param_groups": [{**saved["param_groups"][0], "amsgrad": True}]}
    with pytest.raises(ValueError, match="amsgrad"):
        optim.Adam(net.parameters(), lr=1e-3).load_state_dict(odd)


def test_a_silo_trains_without_importing_torch_dynamo():
    """What learn/optim.py exists for: torch.optim's constructor imports torch._dynamo (~2.8 s of CPU
    in every silo); a LocalLearner's round must not."""
    probe = (
        "import sys, numpy as np\n"
        "from fedcdl.runtime.settings import RunConfig, TrainConfig\n"
        "from fedcdl.learn.learner import ArraySplit, LocalLearner\n"
        "\n"
        "rng = np.random.default_rng(0)\n"
        "split = ArraySplit(rng.integers(0, 256, (16, 1, 32, 32), dtype=np.uint8), rng.random(16, dtype=np.float32))\n"
        "cfg = RunConfig(algo='cdl', train=TrainConfig(batch_size=4, local_steps=2)).validate()\n"
        "learner = LocalLearner(cfg, split, 32)\n"
        "learner.train_round(0); learner.train_round(1)\n"
        "print('torch._dynamo' in sys.modules, learner.steps_done)\n")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "4"], out.stdout + out.stderr


def test_sgd_momentum_resumes_from_its_buffer_and_rejects_another_momentum():
    a, b = _net(0), _net(0)
    opt_a = optim.SGD(a.parameters(), lr=2e-2, momentum=0.9)
    _steps(a, opt_a, 5, seed=1)
    _steps(a, opt_a, 5, seed=2)
    opt_b = optim.SGD(b.parameters(), lr=2e-2, momentum=0.9)
    _steps(b, opt_b, 5, seed=1)
    resumed = optim.SGD(b.parameters(), lr=2e-2, momentum=0.9)
    resumed.load_state_dict(opt_b.state_dict())
    _steps(b, resumed, 5, seed=2)
    assert _same(a, b)  # the buffer came back: a fresh one would have moved b differently
    with pytest.raises(ValueError, match="momentum"):
        optim.SGD(_net(0).parameters(), lr=1e-2, momentum=0.0).load_state_dict(opt_a.state_dict())
    with pytest.raises(ValueError, match="momentum"):
        optim.SGD(_net(0).parameters(), lr=1e-2, momentum=1.0)
