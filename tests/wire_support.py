"""Wire-format test helpers: a secret, the DroNet backbone's tensors, messages and hand-built frames."""

from __future__ import annotations

import hmac
import struct

import numpy as np

from fedcdl.proto import wire
from fedcdl.proto.wire import Message

SECRET = b"run-secret-0123456789abcdef-32byte"  # the 32 bytes a run secret needs at least


def resnet8_tensors(seed: int = 0) -> dict[str, np.ndarray]:
    """The DroNet ResNet-8 backbone state: 314,657 float32 parameters, BN buffers, counters."""
    rng = np.random.default_rng(seed)
    shapes: dict[str, tuple[int, ...]] = {"conv1.weight": (32, 1, 5, 5), "conv1.bias": (32,)}
    bns = []
    for stage, (cin, cout) in enumerate([(32, 32), (32, 64), (64, 128)], start=1):
        p = f"stage{stage}"
        shapes[f"{p}.conv1.weight"] = (cout, cin, 3, 3)
        shapes[f"{p}.conv1.bias"] = (cout,)
        shapes[f"{p}.conv2.weight"] = (cout, cout, 3, 3)
        shapes[f"{p}.conv2.bias"] = (cout,)
        shapes[f"{p}.shortcut.weight"] = (cout, cin, 1, 1)
        shapes[f"{p}.shortcut.bias"] = (cout,)
        bns += [(f"{p}.bn1", cin), (f"{p}.bn2", cout)]
    for name, ch in bns:
        shapes[f"{name}.weight"] = (ch,)
        shapes[f"{name}.bias"] = (ch,)
    shapes["fc.weight"] = (1, 6272)
    shapes["fc.bias"] = (1,)
    tensors = {n: rng.standard_normal(s).astype(np.float32) for n, s in shapes.items()}
    assert sum(a.size for a in tensors.values()) == 314_657
    for name, ch in bns:
        tensors[f"{name}.running_mean"] = rng.standard_normal(ch).astype(np.float32)
        tensors[f"{name}.running_var"] = rng.random(ch).astype(np.float32) + 0.5
        tensors[f"{name}.num_batches_tracked"] = np.array(7, dtype=np.int64)
    return tensors


def message(tensors=None, **overrides) -> Message:
    fields = dict(kind="weights", run="run1", round=3, sender="silo-1", clock_ns=123456789,
                  samples=640, tensors=tensors if tensors is not None else
                  {"w": np.arange(12, dtype=np.float32).reshape(3, 4), "n": np.array(5, np.int64)},
                  meta={"loss": 0.25})
    fields.update(overrides)
    return Message(**fields)


def signed_frame(header: bytes, payload: bytes, secret: bytes = SECRET, flags: int = 1) -> bytes:
    """Assemble a frame with arbitrary header bytes, correctly signed (reaches the parser)."""
    pad = (-(wire.PREAMBLE_BYTES + len(header))) % 8
    body = struct.pack("<4sB3xIQ", wire.MAGIC, flags, len(header), len(payload)) + header \
        + b"\0" * pad + payload
    return body + (hmac.digest(secret, body, "sha256") if flags & 1 else b"")
