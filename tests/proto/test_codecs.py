"""STC (Sattler et al. 2019): sparsity, ternary values, error feedback, wire size, forged payloads."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from fedcdl.proto import codecs, wire
from fedcdl.proto.codecs import StcEncoder
from fedcdl.proto.wire import Message, WireError, decode, encode
from wire_support import SECRET, message, resnet8_tensors, signed_frame


def test_compress_is_sparse_and_ternary():
    tensors = resnet8_tensors(1)
    out = StcEncoder(1 / 400).compress(tensors)
    for name, array in tensors.items():
        t = out[name]
        if array.dtype.kind != "f":
            assert t is array
            continue
        nonzero = t[t != 0]
        assert nonzero.size == codecs.stc_k(array.size, 1 / 400)
        assert np.unique(np.abs(nonzero)).size == 1  # one magnitude mu per tensor
        mu = np.abs(nonzero[0])
        kept = np.abs(array[t != 0])
        assert mu == pytest.approx(kept.mean(), rel=1e-5)
        assert kept.min() >= np.abs(array[t == 0]).max(initial=0)  # top-k by magnitude
        assert np.all(np.sign(t[t != 0]) == np.sign(array[t != 0]))


def test_error_feedback_sum_of_sent_plus_residual_equals_sum_of_inputs():
    rng = np.random.default_rng(3)
    encoder = StcEncoder(0.05)
    sent = np.zeros((20, 30))
    total = np.zeros((20, 30))
    for _ in range(25):
        update = rng.standard_normal((20, 30)).astype(np.float32)
        total += update
        sent += encoder.compress({"w": update})["w"]
    np.testing.assert_allclose(sent + encoder.residual["w"], total, rtol=1e-5, atol=1e-4)


def test_stc_wire_round_trip_and_size():
    tensors = resnet8_tensors(2)
    raw = encode(message(tensors), SECRET)
    ternary = StcEncoder(1 / 400).compress(tensors)
    frame = bytes(encode(message(ternary, codec="stc"), SECRET))
    assert len(frame) < 0.05 * len(raw)
    msg = decode(frame, SECRET, expected_shapes=wire.expected_shapes_of(tensors))
    assert msg.codec == "stc"
    for name, array in ternary.items():
        np.testing.assert_array_equal(msg.tensors[name], array)
        assert msg.tensors[name].dtype == array.dtype


def test_encode_refuses_non_ternary_under_stc():
    with pytest.raises(ValueError):
        encode(message({"w": np.array([1.0, 2.0], np.float32)}, codec="stc"), SECRET)


def _sparse_frame(indices: list[int], size: int = 8, mu: float = 0.5, signs: bytes | None = None) -> bytes:
    k = len(indices)
    segment = np.array(indices, "<u4").tobytes() + (signs if signs is not None else bytes((k + 7) // 8))
    segment += b"\0" * ((-len(segment)) % 8)
    header = msgpack.packb({"v": 1, "kind": "weights", "run": "run1", "round": 0, "sender": "silo-0",
                            "clock_ns": 0, "samples": 1, "codec": "stc", "meta": {},
                            "tensors": [["w", "float32", [size], 0, codecs.stc_segment_bytes(k), [k, mu]]]})
    return signed_frame(header, segment)


def test_forged_sparse_payloads_are_rejected():
    ok = decode(_sparse_frame([1, 5]), SECRET).tensors["w"]
    assert ok.tolist() == [0, 0.5, 0, 0, 0, 0.5, 0, 0]
    for frame in (_sparse_frame([1, 8]), _sparse_frame([2**32 - 1]), _sparse_frame([5, 1]),
                  _sparse_frame([3, 3]), _sparse_frame([1], mu=0.0), _sparse_frame([1], mu=1e300),
                  _sparse_frame([1, 2], signs=b"\x01"), _sparse_frame([1] * 9, size=4)):
        with pytest.raises(WireError) as info:
            decode(frame, SECRET)
        assert info.value.reason == "malformed"


def test_sparse_entry_in_raw_message_is_malformed():
    frame = _sparse_frame([1]).replace(b"\xa3stc", b"\xa3raw")
    with pytest.raises(WireError):
        decode(frame, SECRET)


def test_invalid_sparsity():
    with pytest.raises(ValueError):
        StcEncoder(0.0)
