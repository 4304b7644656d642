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

from fedcdl.proto import wire
from fedcdl.proto.wire import Limits, Message, WireError, decode, encode, peek_header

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
    assert isinstance(frame, bytes)
    for data in (frame, memoryview(frame), bytearray(frame), memoryview(bytearray(frame))):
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


# The totality run draws 10x the profile's example count: 1,000 by default (a few seconds),
# 10,000 with ``--hypothesis-profile=thorough`` (tests/conftest.py; ~45 s, too slow for
# every run). The per-reason properties below pin *which* reason; this one pins that
# nothing but a WireError or a Message ever comes out.
@settings(max_examples=10 * settings().max_examples, deadline=None, suppress_health_check=list(HealthCheck))
@given(_malformed)
def test_decode_is_total(data):
    _total(data)


@settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
@given(_bad_header_signed())
def test_signed_bad_headers_are_rejected_cleanly(data):
    _total(data)
    try:
        peek_header(data)
    except WireError:
        pass


# --------------------------------------------------------------------------- each reason, generated
# Every property below requires rejection *with a named reason* (or acceptance exactly when
# the input is the untouched original), so a decoder that accepts too much fails them.

_BLAKE3_BASE = bytes(encode(message(), SECRET, mac="blake3"))
_BASES = (_BASE, _STC_BASE, _BLAKE3_BASE)
_FAST = dict(deadline=None, suppress_health_check=list(HealthCheck))
_IDS = st.from_regex(r"[A-Za-z0-9_.-]{1,16}", fullmatch=True)


def _regions(frame: bytes) -> tuple[int, int]:
    """(end of header, start of payload): the header padding lies between them."""
    header_len = struct.unpack_from("<I", frame, 8)[0]
    return wire.PREAMBLE_BYTES + header_len, -(-(wire.PREAMBLE_BYTES + header_len) // 8) * 8


@st.composite
def _mutation(draw):
    base = draw(st.sampled_from(_BASES))
    data = bytearray(base)
    for pos in draw(st.lists(st.integers(0, len(base) - wire.TAG_BYTES - 1), min_size=1, max_size=4)):
        data[pos] = draw(st.integers(0, 255))
    return base, bytes(data)


@settings(**_FAST)
@given(_mutation())
def test_mutated_bytes_before_the_tag_are_rejected_bad_signature_past_the_preamble(case):
    base, data = case
    if data == base:  # a no-op mutation: the original frame
        decode(data, SECRET, expected_run="run1")
        return
    changed = [i for i in range(len(base)) if data[i] != base[i]]
    header_end, payload_start = _regions(base)
    got = reason(data, expected_run="run1")
    if all(wire.PREAMBLE_BYTES <= i < header_end or i >= payload_start for i in changed):
        assert got == "bad_signature", (changed, got)  # header or payload bytes: the tag catches it
    else:  # the preamble or the header padding, checked before the tag
        assert got in {"malformed", "oversized", "unsigned", "bad_signature"}, (changed, got)


@settings(**_FAST)
@given(st.sampled_from(_BASES), st.binary(min_size=32, max_size=32))
def test_a_forged_tag_is_bad_signature_unless_it_is_the_true_tag(base, tag):
    data = base[:-32] + tag
    if tag == base[-32:]:
        decode(data, SECRET)
    else:
        assert reason(data) == "bad_signature"


@settings(**_FAST)
@given(st.sampled_from(_BASES), st.data())
def test_truncated_or_extended_frames_are_rejected_unless_identical(base, data):
    cut = data.draw(st.integers(0, len(base)))
    same_length = data.draw(st.booleans())  # half the cases: the cut part replaced in place
    frame = base[:cut] + data.draw(st.binary(min_size=len(base) - cut, max_size=len(base) - cut)
                                   if same_length else st.binary(max_size=40))
    if frame == base:
        decode(frame, SECRET)
    elif cut < wire.PREAMBLE_BYTES:
        reason(frame)  # the preamble itself replaced: any reason, but rejected
    elif len(frame) != len(base):
        assert reason(frame) == "malformed"  # the lengths no longer add up
    else:
        header_end, payload_start = _regions(base)
        padding = any(frame[i] != base[i] for i in range(header_end, payload_start))
        assert reason(frame) in ({"malformed", "bad_signature"} if padding else {"bad_signature"})


@st.composite
def _small_tensors(draw, finite: bool = True):
    names = draw(st.lists(st.sampled_from(["a", "b", "c", "n", "x.y"]), min_size=1, max_size=4, unique=True))
    out = {}
    for name in names:
        dtype = draw(st.sampled_from(sorted(wire.DTYPES)))
        shape = tuple(draw(st.lists(st.integers(0, 3), max_size=3)))
        values = draw(st.lists(st.floats(-100, 100, allow_nan=False, allow_infinity=False),
                               min_size=int(np.prod(shape)), max_size=int(np.prod(shape))))
        out[name] = np.array(values, np.float64).reshape(shape).astype(dtype)
    return out


@settings(**_FAST)
@given(_IDS, _small_tensors(), st.sampled_from(wire.MACS))
def test_a_signed_frame_of_another_run_is_wrong_run(run, tensors, mac):
    frame = bytes(encode(message(tensors, run=run), SECRET, mac=mac))
    if run == "run1":
        assert decode(frame, SECRET, expected_run="run1").run == "run1"
    else:
        assert reason(frame, expected_run="run1") == "wrong_run"


_SPEC = st.tuples(st.sampled_from(sorted(wire.DTYPES)), st.lists(st.integers(0, 4), max_size=3).map(tuple))


@settings(**_FAST)
@given(_small_tensors(), st.dictionaries(st.sampled_from(["a", "b", "c", "n", "x.y", "w"]), _SPEC, max_size=4),
       st.data())
def test_any_expected_shape_that_differs_is_wrong_shape(tensors, expected, data):
    actual = wire.expected_shapes_of(tensors)
    if data.draw(st.booleans()):  # a near miss: the true table with one entry changed
        expected = dict(actual)
        name = data.draw(st.sampled_from(sorted(actual)))
        expected[name] = data.draw(_SPEC)
    frame = bytes(encode(message(tensors), SECRET))
    if {k: (d, tuple(s)) for k, (d, s) in expected.items()} == {k: (d, tuple(s)) for k, (d, s) in actual.items()}:
        decode(frame, SECRET, expected_shapes=expected)
    else:
        assert reason(frame, expected_shapes=expected) == "wrong_shape"


@settings(**_FAST)
@given(_small_tensors(), st.data())
def test_one_non_finite_value_anywhere_is_non_finite_naming_its_tensor(tensors, data):
    floats = sorted(n for n, a in tensors.items() if a.dtype.name in wire.FLOAT_DTYPES and a.size)
    if not floats:
        decode(encode(message(tensors), SECRET), SECRET)
        return
    name = data.draw(st.sampled_from(floats))
    flat = tensors[name].reshape(-1)
    flat[data.draw(st.integers(0, flat.size - 1))] = data.draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    frame = bytes(encode(message(tensors), SECRET))
    with pytest.raises(WireError) as info:
        decode(frame, SECRET)
    assert (info.value.reason, info.value.detail) == ("non_finite", name)
    decode(frame, SECRET, allow_non_finite=True)


@settings(**_FAST)
@given(st.sampled_from(_BASES), st.data())
def test_frames_over_a_limit_are_oversized(base, data):
    assert reason(base, limits=Limits(max_message_bytes=data.draw(st.integers(0, len(base) - 1)))) == "oversized"
    header_len = struct.unpack_from("<I", base, 8)[0]
    assert reason(base, limits=Limits(max_header_bytes=data.draw(st.integers(0, header_len - 1)))) == "oversized"
    decode(base, SECRET, limits=Limits(max_message_bytes=len(base), max_header_bytes=header_len))
    dims = data.draw(st.lists(st.integers(2**11, 2**20), min_size=3, max_size=3))
    table = [["w", "float32", dims, 0, 8, None]]
    assert reason(signed_frame(_header(tensors=table), PAYLOAD)) == "oversized"


@settings(**_FAST)
@given(_small_tensors(), _IDS)
def test_any_frame_without_a_tag_is_unsigned(tensors, run):
    assert reason(bytes(encode(message(tensors, run=run), b"")), expected_run="run1") == "unsigned"


@settings(**_FAST)
@given(st.integers(0, 2**32).filter(lambda v: v != wire.SCHEMA_VERSION))
def test_any_other_schema_version_is_bad_version(version):
    assert reason(signed_frame(_header(v=version), PAYLOAD)) == "bad_version"


@settings(**_FAST)
@given(st.one_of(st.text(max_size=12), st.integers(-2**63, 2**64 - 1), st.none()).filter(lambda k: k not in wire.KINDS))
def test_any_unknown_kind_is_wrong_kind(kind):
    assert reason(signed_frame(_header(kind=kind), PAYLOAD)) == "wrong_kind"


@settings(**_FAST)
@given(st.binary(max_size=256).filter(lambda b: not b.startswith(wire.MAGIC)))
def test_bytes_that_are_not_a_frame_are_malformed(data):
    assert reason(data) == "malformed"


def _inbox_frame(round_: int, sender: str) -> bytes:
    return bytes(encode(message(round=round_, sender=sender), SECRET))


@settings(**_FAST)
@given(st.integers(1, 50), st.integers(0, 200), st.integers(0, 3), st.integers(0, 6))
def test_the_inbox_rejects_stale_and_future_rounds_by_reason(current, round_, window, extra):
    from fedcdl.proto import keys
    from fedcdl.proto.inbox import Inbox

    box = Inbox(SECRET, "run1", "weights", window_rounds=window, horizon_rounds=window + extra)
    box.advance(current)
    box.on_message(keys.weights("run1", "silo-1"), _inbox_frame(round_, "silo-1"))
    if round_ < current:
        assert (box.accepted, dict(box.rejected)) == (0, {"stale_round": 1})
    elif round_ > current + window:
        assert (box.accepted, dict(box.rejected)) == (0, {"future_round": 1})
        # within the horizon it still tells how far its sender has got; past it, nothing
        assert box.newest_round() == (round_ if round_ <= current + window + extra else -1)
    else:
        assert (box.accepted, dict(box.rejected)) == (1, {})


@settings(**_FAST)
@given(_IDS, _IDS)
def test_the_inbox_rejects_a_sender_not_named_by_its_key(on_key, sender):
    from fedcdl.proto import keys
    from fedcdl.proto.inbox import Inbox

    box = Inbox(SECRET, "run1", "weights")
    box.on_message(keys.weights("run1", on_key), _inbox_frame(0, sender))
    assert (box.accepted, dict(box.rejected)) == ((1, {}) if on_key == sender else (0, {"wrong_sender": 1}))
    box = Inbox(SECRET, "run1", "weights", allowed_senders={"silo-0"})
    box.on_message(keys.weights("run1", sender), _inbox_frame(0, sender))
    assert (box.accepted, dict(box.rejected)) == ((1, {}) if sender == "silo-0" else (0, {"wrong_sender": 1}))


def test_every_reject_reason_has_a_generated_property_here():
    """A reason added to REJECT_REASONS must get its property above (this list is the index)."""
    covered = {"malformed", "oversized", "bad_version", "unsigned", "bad_signature", "wrong_run",
               "wrong_kind", "wrong_shape", "non_finite", "stale_round", "future_round", "wrong_sender"}
    assert covered == set(wire.REJECT_REASONS)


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
