"""How a local step runs on the hardware: memory format of models and batches, bf16 autocast.

Two settings of ``[train]``, both chosen for speed without changing what travels:

- ``memory_format``: ``"channels_last"`` (default) stores convolution weights and
  activations NHWC, the layout oneDNN's CPU convolutions run fastest in (measured by
  bench/bench_step.py); ``"contiguous"`` keeps PyTorch's NCHW. Same numerics class (fp32,
  deterministic), different bits. Models without 4-D convolution weights are left as they are.
- ``precision``: ``"fp32"`` (default) or ``"bf16"``: the forward pass runs under
  ``torch.autocast`` in bfloat16; the loss is computed in fp32 from the upcast output, and
  parameters, gradients, Adam moments and the exchanged weights stay fp32.

Evaluation (``learn.evaluate.predict``) follows the model's memory format but always runs
fp32: reported RMSE and MAE are never bf16 numbers.

bf16 on a CPU needs AVX512-BF16 or AMX to be fast. On an AVX-512 CPU without them oneDNN
emulates it (measured here: slower than fp32 channels_last, docs/PERFORMANCE.md section 5);
such a run is allowed, with a warning, so a bf16 experiment can be reproduced on any
AVX-512 machine. Where oneDNN has no bf16 at all it is refused with a ConfigError naming
``[train] precision``. The learner runs on the CPU; the CUDA branch is for a model placed
on a GPU.
"""

from __future__ import annotations

import contextlib
import functools
import logging
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from fedcdl.runtime.settings import MEMORY_FORMATS, PRECISIONS, ConfigError

log = logging.getLogger("fedcdl.precision")

CPU_BF16_FLAGS = ("avx512_bf16", "amx_bf16")  # /proc/cpuinfo flags of native bf16 arithmetic


@dataclass(frozen=True)
class Bf16Support:
    """Whether bf16 autocast can run on a device: ``native``, ``emulated`` or ``none``."""

    device: str
    kind: str
    reason: str

    @property
    def usable(self) -> bool:
        return self.kind != "none"


def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> frozenset[str]:
    """The first CPU's feature flags (empty where /proc/cpuinfo is not there, e.g. macOS)."""
    try:
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("flags"):
                return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


@functools.cache
def bf16_support(device: str = "cpu") -> Bf16Support:
    """What bf16 would run on here: native instructions, oneDNN emulation, or nothing."""
    if device.startswith("cuda"):
        if torch.cuda.is_available() and torch.cuda.is_bf16_supported():
            return Bf16Support(device, "native", f"CUDA device {torch.cuda.get_device_name()} supports bf16")
        return Bf16Support(device, "none", "no CUDA device with bf16 support")
    native = set(cpu_flags() & set(CPU_BF16_FLAGS))
    for flag, probe in (("avx512_bf16", "_is_avx512_bf16_supported"), ("amx_bf16", "_is_amx_tile_supported")):
        if getattr(torch.cpu, probe, lambda: False)():
            native.add(flag)
    onednn_probe = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
    onednn = torch.backends.mkldnn.is_available() and onednn_probe is not None and bool(onednn_probe())
    if native and onednn:
        return Bf16Support(device, "native", f"CPU has {', '.join(sorted(native))}")
    if onednn:
        return Bf16Support(device, "emulated", "CPU has no AVX512-BF16 or AMX: oneDNN emulates bf16 "
                                               "(bf16 rounding, fp32 accumulation; "
                                               "slower than fp32 channels_last, bench/bench_step.py)")
    return Bf16Support(device, "none", "CPU has no bf16 support in oneDNN (needs AVX-512)")


def module_device(module: nn.Module) -> str:
    parameter = next(module.parameters(), None)
    return "cpu" if parameter is None else parameter.device.type


def check_precision(precision: str, device: str = "cpu") -> None:
    """Refuse a precision this device cannot run; warn once when bf16 is only emulated."""
    if precision not in PRECISIONS:
        raise ConfigError(f"[train] precision: {precision!r} is not one of {list(PRECISIONS)}")
    if precision == "fp32":
        return
    support = bf16_support(device)
    if not support.usable:
        raise ConfigError(f"[train] precision: 'bf16' cannot run on {device}: {support.reason}; use 'fp32'")
    if support.kind == "emulated":
        _warn_once(support.reason)


@functools.cache
def _warn_once(reason: str) -> None:
    log.warning("[train] precision = 'bf16': %s", reason)


def has_convolutions(module: nn.Module) -> bool:
    return any(p.dim() == 4 for p in module.parameters())


def prepare_model(module: nn.Module, memory_format: str) -> nn.Module:
    """Put a convolutional model in ``memory_format`` (in place; returned for chaining)."""
    if memory_format not in MEMORY_FORMATS:
        raise ConfigError(f"[train] memory_format: {memory_format!r} is not one of {list(MEMORY_FORMATS)}")
    if memory_format == "channels_last" and has_convolutions(module):
        module.to(memory_format=torch.channels_last)
    return module


def memory_format_of(module: nn.Module) -> torch.memory_format:
    """The layout a model's convolutions are stored in, read from its first unambiguous
    4-D weight (a 1-input-channel or 1x1 kernel is both NCHW- and NHWC-contiguous)."""
    for parameter in module.parameters():
        if parameter.dim() == 4:
            nchw = parameter.is_contiguous()
            nhwc = parameter.is_contiguous(memory_format=torch.channels_last)
            if nchw != nhwc:
                return torch.channels_last if nhwc else torch.contiguous_format
    return torch.contiguous_format


def prepare_batch(images: torch.Tensor, memory_format: torch.memory_format) -> torch.Tensor:
    """A 4-D batch in the model's layout (a no-op copy-free view for 1-channel frames)."""
    if images.dim() == 4 and memory_format is torch.channels_last:
        return images.contiguous(memory_format=torch.channels_last)
    return images


def forward_context(precision: str, device: str = "cpu") -> contextlib.AbstractContextManager:
    """The context a training forward pass runs in: bf16 autocast, or nothing for fp32."""
    if precision == "bf16":
        return torch.autocast(device_type=device, dtype=torch.bfloat16)
    return contextlib.nullcontext()
