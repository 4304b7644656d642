"""The configurable message MAC: HMAC-SHA256 (default) and keyed BLAKE3."""

from __future__ import annotations

import hashlib
import hmac

import blake3
import numpy as np
import pytest

from fedcdl.proto import wire
from fedcdl.proto.wire import Message, WireError, decode, encode

SECRET = b"mac-test-secret-of-thirty-two-bytes"


def _msg() -> Message:
    return Message("weights", "run1", 3, "silo-1", 0, 10, {"w": np.arange(6, dtype=np.float32).reshape(2, 3)})


def _reason(frame: bytes) -> str:
    with pytest.raises(WireError) as err:
        decode(frame, SECRET)
    return err.value.reason


def test_default_is_hmac_sha256_with_mac_byte_zero():
    frame = encode(_msg(), SECRET)
    assert frame[5] == 0
    assert frame[-32:] == hmac.new(SECRET, frame[:-32], hashlib.sha256).digest()


def test_blake3_round_trip_and_tamper():
    frame = encode(_msg(), SECRET, mac="blake3")
    assert frame[5] == 1
    key = blake3.blake3(SECRET, derive_key_context="fedcdl wire mac v1").digest()
    assert frame[-32:] == blake3.blake3(frame[:-32], key=key).digest()
    assert np.array_equal(decode(frame, SECRET).tensors["w"], _msg().tensors["w"])
    flipped = bytearray(frame)
    flipped[-40] ^= 1  # payload byte
    assert _reason(bytes(flipped)) == "bad_signature"
    downgraded = bytearray(frame)
    downgraded[5] = 0  # claim HMAC-SHA256 over a BLAKE3 tag
    assert _reason(bytes(downgraded)) == "bad_signature"
    with pytest.raises(WireError) as err:
        decode(frame, b"other-secret")
    assert err.value.reason == "bad_signature"


def test_unknown_mac_id_is_malformed():
    frame = bytearray(encode(_msg(), SECRET))
    frame[5] = 7
    assert _reason(bytes(frame)) == "malformed"


def test_a_channel_signs_with_the_mac_it_is_given():
    from fedcdl.proto.channel import Channel
    from fedcdl.proto.memory_bus import MemoryHub

    hub = MemoryHub()
    frames = []
    hub.endpoint().subscribe("run/x", lambda key, data: frames.append(bytes(data)))
    for mac in ("blake3", None):
        Channel(hub.endpoint(), SECRET, "run", "silo-0", mac=mac).send("run/x", "weights", 0, {})
    assert [frame[5] for frame in frames] == [1, 0] and wire.DEFAULT_MAC == "hmac-sha256"
