"""Wire format: round trips, every reject reason, and the totality of decode (hypothesis)."""

from __future__ import annotations

import hashlib
import hmac
import struct

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from proto import wire
from proto.wire import Limits, Message, WireError, decode, encode, peek_header

from wire_support import SECRET, message, resnet8_tensors, signed_frame  # noqa: E402


def reason(data, **kwargs) -> str:
    with pytest.raises(WireError) as info:
        decode(data, SECRET, **kwargs)
    assert info.value.reason in wire.REJECT_REASONS
    return info.value.reason


def test_round_trip_resnet8_views_little_endian():
    tensors = resnet8_tensors()
    frame = bytes(encode(message(tensors), SECRET))
    assert len(frame) < sum(a.nbytes for a in tensors.values()) + 8192
    msg = decode(frame, SECRET, expected_run="run1", expected_shapes=wire.expected_shapes_of(tensors))
    assert (msg.kind, msg.run, msg.round, msg.sender, msg.samples, msg.meta) == \
        ("weights", "run1", 3, "silo-1", 640, {"loss": 0.25})
    assert msg.nbytes == len(frame)
    for name, array in tensors.items():
        np.testing.assert_array_equal(msg.tensors[name], array)
        assert msg.tensors[name].dtype.byteorder in "<="
        assert msg.tensors[name].base is not None  # a view, not a copy
        assert not msg.tensors[name].flags.writeable


def test_memoryview_and_bytearray_inputs_and_big_endian_source():
    arr = np.arange(6, dtype=">f4").reshape(2, 3)
    frame = encode(message({"w": arr}), SECRET)
    for data in (frame, memoryview(frame), bytes(frame)):
        np.testing.assert_array_equal(decode(data, SECRET).tensors["w"], arr)


def test_empty_and_zero_size_tensors():
    msg = decode(encode(message({}), SECRET), SECRET)
    assert msg.tensors == {}
    msg = decode(encode(message({"e": np.zeros((0, 3), np.float32)}), SECRET), SECRET)
    assert msg.tensors["e"].shape == (0, 3)


def test_reject_reasons():
    frame = bytes(encode(message(), SECRET))
    assert reason(frame[:-1]) == "malformed"
    assert reason(b"XXXX" + frame[4:]) == "malformed"
    assert reason(frame, limits=Limits(max_message_bytes=len(frame) - 1)) == "oversized"
    assert reason(frame[:-32] + bytes(32)) == "bad_signature"
    with pytest.raises(WireError) as info:
        decode(frame, b"another secret")
    assert info.value.reason == "bad_signature"
    assert reason(bytes(encode(message(), b""))) == "unsigned"
    assert reason(frame, expected_run="run2") == "wrong_run"
    assert reason(frame, expected_shapes={"w": ("float32", (4, 3)), "n": ("int64", ())}) == "wrong_shape"
    assert reason(frame, expected_shapes={"w": ("float32", (3, 4))}) == "wrong_shape"
    assert reason(bytes(encode(message({"w": np.array([1.0, np.nan], np.float32)}), SECRET))) == "non_finite"
    assert reason(bytes(encode(message({"w": np.array([np.inf], np.float16)}), SECRET))) == "non_finite"
    decode(bytes(encode(message({"w": np.array([np.nan], np.float32)}), SECRET)), SECRET,
           allow_non_finite=True)
    assert reason("not bytes") == "malformed"
    assert reason(12) == "malformed"


def _header(**changes) -> bytes:
    base = {"v": 1, "kind": "weights", "run": "run1", "round": 0, "sender": "silo-0",
            "clock_ns": 0, "samples": 1, "codec": "raw", "meta": {},
            "tensors": [["w", "float32", [2], 0, 8, None]]}
    base.update(changes)
    return msgpack.packb({k: v for k, v in base.items() if v is not ...})


PAYLOAD = np.array([1.0, 2.0], "<f4").tobytes()


def test_signed_but_bad_headers():
    assert decode(signed_frame(_header(), PAYLOAD), SECRET).tensors["w"].tolist() == [1.0, 2.0]
    assert reason(signed_frame(_header(v=2), PAYLOAD)) == "bad_version"
    assert reason(signed_frame(_header(kind="gossip"), PAYLOAD)) == "wrong_kind"
    assert reason(signed_frame(_header(round=-1), PAYLOAD)) == "malformed"
    assert reason(signed_frame(_header(round=True), PAYLOAD)) == "malformed"
    assert reason(signed_frame(_header(samples=1.5), PAYLOAD)) == "malformed"
    assert reason(signed_frame(_header(sender="a/b"), PAYLOAD)) == "malformed"
    assert reason(signed_frame(_header(meta=...), PAYLOAD)) == "malformed"
    assert reason(signed_frame(_header(extra=1), PAYLOAD)) == "malformed"
    assert reason(signed_frame(_header(tensors=[["w", "object", [2], 0, 8, None]]), PAYLOAD)) == "malformed"
    assert reason(signed_frame(_header(tensors=[["w", "float32", [-2], 0, 8, None]]), PAYLOAD)) == "malformed"
    assert reason(signed_frame(_header(tensors=[["w", "float32", [3], 0, 12, None]]), PAYLOAD)) == "malformed"
    assert reason(signed_frame(_header(tensors=[["w", "float32", [1], 0, 4, None]]), PAYLOAD)) == "malformed"
    assert reason(signed_frame(_header(tensors=[["w", "float32", [1], 4, 4, None]]), PAYLOAD)) == "malformed"
    assert reason(signed_frame(_header(tensors=[["w", "float32", [2], 0, 8, None]] * 2), PAYLOAD * 2)) == "malformed"
    assert reason(signed_frame(_header(tensors=[["w", "float32", [2**20, 2**20], 0, 8, None]]), PAYLOAD)) == "oversized"
    assert reason(signed_frame(msgpack.packb([1, 2, 3]), PAYLOAD)) == "malformed"
    assert reason(signed_frame(b"\xc1", PAYLOAD)) == "malformed"  # reserved msgpack byte
    assert reason(signed_frame(_header(), PAYLOAD, flags=3)) == "malformed"
    # Timestamp extension types and huge containers are refused by the parser limits.
    assert reason(signed_frame(_header(meta={"t": msgpack.Timestamp(1, 0)}), PAYLOAD)) == "malformed"
    big = _header(meta={str(i): i for i in range(300)})
    assert reason(signed_frame(big, PAYLOAD)) == "malformed"


def test_peek_header_reads_without_verifying():
    frame = bytes(encode(message(), SECRET))
    header = peek_header(frame[:-32] + bytes(32))
    assert header["round"] == 3 and header["sender"] == "silo-1"
    with pytest.raises(WireError):
        peek_header(b"garbage")


def test_encode_refuses_bad_messages():
    with pytest.raises(ValueError):
        encode(message(kind="nope"), SECRET)
    with pytest.raises(ValueError):
        encode(message(sender="a b"), SECRET)
    with pytest.raises(ValueError):
        encode(message({"w": np.array(["x"])}), SECRET)


# --------------------------------------------------------------------------- totality

_BASE = bytes(encode(message(), SECRET))
_STC_BASE = bytes(encode(message({"w": np.array([0, 2.0, 0, -2.0, 0], np.float32)}, codec="stc"), SECRET))

_scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**64, 2**64), st.floats(allow_nan=True),
                     st.text(max_size=8), st.binary(max_size=8))
_values = st.recursive(_scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                         st.dictionaries(st.text(max_size=4), inner, max_size=4)),
                       max_leaves=12)


@st.composite
def _mutated(draw):
    base = bytearray(draw(st.sampled_from([_BASE, _STC_BASE])))
    for _ in range(draw(st.integers(1, 4))):
        pos = draw(st.integers(0, len(base) - 1))
        base[pos] = draw(st.integers(0, 255))
    return bytes(base)


@st.composite
def _truncated_or_extended(draw):
    base = draw(st.sampled_from([_BASE, _STC_BASE]))
    cut = draw(st.integers(0, len(base)))
    return base[:cut] + draw(st.binary(max_size=16))


@st.composite
def _forged_tag(draw):
    base = draw(st.sampled_from([_BASE, _STC_BASE]))
    return base[:-32] + draw(st.binary(min_size=32, max_size=32))


@st.composite
def _bad_header_signed(draw):
    """A correctly signed frame whose header has fields replaced by arbitrary values."""
    header = {"v": 1, "kind": "weights", "run": "run1", "round": 0, "sender": "silo-0", "clock_ns": 0,
              "samples": 1, "codec": draw(st.sampled_from(["raw", "stc"])), "meta": {},
              "tensors": [["w", "float32", [2], 0, 8, None]]}
    for key in draw(st.lists(st.sampled_from(sorted(header) + ["tensors.0", "tensors.5", "extra"]),
                             min_size=1, max_size=3)):
        value = draw(_values)
        if key.startswith("tensors."):
            old = header["tensors"]
            first = old[0] if isinstance(old, list) and old and isinstance(old[0], list) else None
            header["tensors"] = [list(first) if first is not None else ["w", "float32", [2], 0, 8, None]]
            entry = header["tensors"][0]
            index = int(key.split(".")[1])
            if len(entry) > index:
                entry[index] = value
        else:
            header[key] = value
    if draw(st.booleans()):  # a sparse entry with arbitrary k / mu / positions
        header["codec"] = "stc"
        k = draw(st.integers(0, 4))
        header["tensors"] = [["w", "float32", [draw(st.integers(0, 6))], 0, 4 * k + (k + 7) // 8,
                              [k, draw(st.one_of(st.floats(), st.integers()))]]]
    payload = draw(st.binary(max_size=48)) if draw(st.booleans()) else PAYLOAD
    try:
        packed = msgpack.packb(header)
    except Exception:
        packed = msgpack.packb({"v": 1})
    return signed_frame(packed, payload)


_malformed = st.one_of(st.binary(max_size=256), _mutated(), _truncated_or_extended(), _forged_tag(),
                       _bad_header_signed())


def _total(data: bytes) -> None:
    try:
        msg = decode(data, SECRET, expected_run="run1")
    except WireError as exc:
        assert exc.reason in wire.REJECT_REASONS
    else:
        assert isinstance(msg, Message)


@settings(max_examples=10_000, deadline=None, suppress_health_check=list(HealthCheck))
@given(_malformed)
def test_decode_is_total_10k(data):
    _total(data)


@settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
@given(_bad_header_signed())
def test_signed_bad_headers_are_rejected_cleanly(data):
    _total(data)
    try:
        peek_header(data)
    except WireError:
        pass


def test_hmac_is_sha256_over_everything_before_the_tag():
    frame = bytes(encode(message(), SECRET))
    assert frame[-32:] == hmac.new(SECRET, frame[:-32], hashlib.sha256).digest()


# --------------------------------------------------------------------------- reused buffers and views

def _stc_message() -> Message:
    return message({"w": np.array([0, 2.0, 0, -2.0, 0], np.float32), "n": np.array(5, np.int64),
                    "h": np.array([0, 1.5, 0], np.float16)}, codec="stc")


@pytest.mark.parametrize("mac", wire.MACS)
def test_frame_encoder_writes_the_bytes_of_encode_into_one_reused_buffer(mac):
    encoder = wire.FrameEncoder(SECRET, mac)
    first = encoder.encode(message(resnet8_tensors(0)))
    assert isinstance(first, bytearray) and bytes(first) == encode(message(resnet8_tensors(0)), SECRET, mac=mac)
    first[:] = b"\xff" * len(first)  # stale bytes everywhere, padding included, must be overwritten
    again = encoder.encode(message(resnet8_tensors(1)))
    assert again is first  # same size: the same buffer, no new allocation
    assert bytes(again) == encode(message(resnet8_tensors(1)), SECRET, mac=mac)
    for msg in (_stc_message(), message({}), message({"e": np.zeros((0, 3), np.float32)}), message()):
        assert bytes(encoder.encode(msg)) == encode(msg, SECRET, mac=mac)  # sizes change: new buffers
    assert bytes(wire.FrameEncoder(b"").encode(message())) == encode(message(), b"")
    with pytest.raises(ValueError):
        wire.FrameEncoder(SECRET, "md5")


def test_decoded_message_does_not_change_when_the_encoder_buffer_is_reused():
    encoder = wire.FrameEncoder(SECRET)
    received = bytes(encoder.encode(message(resnet8_tensors(0))))  # what a bus hands a subscriber
    msg = decode(received, SECRET)
    encoder.encode(message(resnet8_tensors(1)))  # the next message, same size, same buffer
    for name, array in resnet8_tensors(0).items():
        np.testing.assert_array_equal(msg.tensors[name], array)
    # The documented lifetime: a frame decoded straight out of the encoder's buffer is a
    # view of it, valid only until the next encode (so never keep one; buses copy).
    live = decode(encoder.encode(message(resnet8_tensors(2))), SECRET)
    np.testing.assert_array_equal(live.tensors["fc.bias"], resnet8_tensors(2)["fc.bias"])
    encoder.encode(message(resnet8_tensors(3)))
    np.testing.assert_array_equal(live.tensors["fc.bias"], resnet8_tensors(3)["fc.bias"])


def test_views_over_bytearray_and_memoryview_inputs_are_read_only():
    frame = encode(message(resnet8_tensors()), SECRET)
    for data in (bytearray(frame), memoryview(bytearray(frame)), memoryview(frame)):
        msg = decode(data, SECRET)
        for name, array in msg.tensors.items():
            assert not array.flags.writeable, name
            with pytest.raises(ValueError):
                array[...] = 0
        np.testing.assert_array_equal(msg.tensors["conv1.weight"], resnet8_tensors()["conv1.weight"])
    assert not decode(encode(_stc_message(), SECRET), SECRET).tensors["n"].flags.writeable


def test_non_finite_found_in_every_position_and_dtype_but_never_in_integers():
    base = {"a": np.ones(3, np.float32), "b": np.ones(4, np.float32), "i": np.array(1, np.int64),
            "c": np.ones(5, np.float32), "h": np.ones(3, np.float16), "d": np.ones(2, np.float64)}
    assert decode(encode(message(base), SECRET), SECRET).tensors.keys() == base.keys()
    for name in ("a", "b", "c", "h", "d"):
        for bad in (np.nan, np.inf, -np.inf):
            tensors = {k: v.copy() for k, v in base.items()}
            tensors[name][-1] = bad
            with pytest.raises(WireError) as info:
                decode(encode(message(tensors), SECRET), SECRET)
            assert (info.value.reason, info.value.detail) == ("non_finite", name)
    # integers whose bytes read as float32 NaN / inf are not floats: accepted
    nan_bits = np.array([0x7FC000007FC00000, 0x7F800000], np.int64)
    tensors = dict(base, i=nan_bits, j=np.array([0x7FC00000, 0x7F800000], np.uint32))
    np.testing.assert_array_equal(decode(encode(message(tensors), SECRET), SECRET).tensors["i"], nan_bits)


def test_non_zero_padding_between_tensors_is_malformed():
    table = [["w", "float32", [1], 0, 4, None], ["v", "float32", [1], 8, 4, None]]
    good = np.array([1.0], "<f4").tobytes() + bytes(4) + np.array([2.0], "<f4").tobytes() + bytes(4)
    assert decode(signed_frame(_header(tensors=table), good), SECRET).tensors["v"].tolist() == [2.0]
    bad = good[:4] + b"\x00\x01\x00\x00" + good[8:]
    assert reason(signed_frame(_header(tensors=table), bad)) == "malformed"
    assert reason(signed_frame(_header(tensors=table), good[:12] + b"\x01" + bytes(3))) == "malformed"
