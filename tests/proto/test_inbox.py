"""Inbox: verification, latest per (sender, round), round window, bounded memory, wait()."""

from __future__ import annotations

import threading
import time

import numpy as np

from proto import keys
from proto.memory_bus import MemoryHub
from proto.inbox import Inbox
from proto.wire import Message, encode, expected_shapes_of
from wire_support import SECRET

RUN = "run1"
SHAPES = {"w": ("float32", (4,))}


def frame(sender="silo-1", round_=0, value=1.0, run=RUN, kind="weights", secret=SECRET, shape=(4,)):
    msg = Message(kind=kind, run=run, round=round_, sender=sender, clock_ns=0, samples=1,
                  tensors={"w": np.full(shape, value, np.float32)})
    return bytes(encode(msg, secret))


def inbox(**kw):
    return Inbox(SECRET, RUN, "weights", expected_shapes=SHAPES, **kw)


def test_accepts_and_keeps_latest_per_sender_and_round():
    box = inbox()
    box.on_message(keys.weights(RUN, "silo-1"), frame(value=1.0))
    box.on_message(keys.weights(RUN, "silo-1"), frame(value=2.0))
    got = box.messages(0)
    assert list(got) == ["silo-1"] and got["silo-1"].tensors["w"][0] == 2.0
    assert box.accepted == 2 and box.buffered_bytes == len(frame())


def test_rejects_are_counted_never_raised():
    box = inbox()
    key = keys.weights(RUN, "silo-1")
    box.on_message(key, b"garbage")
    box.on_message(key, frame(secret=b"wrong-secret-but-long-enough-32b"))
    box.on_message(key, frame(run="run2"))
    box.on_message(key, frame(kind="metrics"))
    box.on_message(key, frame(shape=(5,)))
    box.on_message(key, frame(value=float("nan")))
    box.on_message(keys.weights(RUN, "silo-2"), frame(sender="silo-1"))
    box.on_message(key, frame(round_=3))
    box.on_message(key, None)  # type: ignore[arg-type]
    box.advance(2)
    box.on_message(key, frame(round_=1))
    assert dict(box.rejected) == {"malformed": 2, "bad_signature": 1, "wrong_run": 1, "wrong_kind": 1,
                                  "wrong_shape": 1, "non_finite": 1, "wrong_sender": 1,
                                  "future_round": 1, "stale_round": 1}
    assert box.accepted == 0


def test_buffered_message_survives_reuse_of_a_mutable_payload():
    box = inbox()
    payload = bytearray(frame(value=1.0))
    box.on_message(keys.weights(RUN, "silo-1"), payload)
    payload[:] = frame(value=2.0)  # the sender's reused buffer, next message
    assert box.messages(0)["silo-1"].tensors["w"].tolist() == [1.0] * 4
    box.on_message(keys.weights(RUN, "silo-2"), memoryview(frame(sender="silo-2", value=3.0)))
    assert box.messages(0)["silo-2"].tensors["w"].tolist() == [3.0] * 4


def test_allowed_senders():
    box = inbox(allowed_senders={"silo-1"})
    box.on_message(keys.weights(RUN, "silo-9"), frame(sender="silo-9"))
    assert box.rejected["wrong_sender"] == 1


def test_window_and_advance_free_memory():
    box = inbox(window_rounds=2)
    for r in range(4):
        box.on_message(keys.weights(RUN, "silo-1"), frame(round_=r))
    assert box.rejected["future_round"] == 1
    assert box.buffered_bytes == 3 * len(frame())
    box.advance(2)
    assert box.messages(0) == {} and box.buffered_bytes == 1 * len(frame())
    assert set(box.take(2)) == {"silo-1"} and box.buffered_bytes == 0


def test_memory_stays_bounded_under_flood():
    size = len(frame())
    box = inbox(window_rounds=1, max_buffered_bytes=10 * size)
    for i in range(200):
        sender = f"silo-{i % 50}"
        box.on_message(keys.weights(RUN, sender), frame(sender=sender, round_=i % 3))
    assert box.buffered_bytes <= 10 * size
    assert box.rejected["oversized"] > 0 and box.rejected["future_round"] > 0
    assert box.buffered_bytes == sum(m.nbytes for r in (0, 1) for m in box.messages(r).values())


def test_wait_returns_when_all_arrive():
    box = inbox()
    hub = MemoryHub()
    rx, tx = hub.endpoint(), hub.endpoint()
    rx.subscribe(keys.weights_all(RUN), box.on_message)

    def send():
        time.sleep(0.1)
        for s in ("silo-1", "silo-2"):
            tx.publish(keys.weights(RUN, s), frame(sender=s))

    threading.Thread(target=send).start()
    t0 = time.monotonic()
    got = box.wait(0, {"silo-1", "silo-2"}, deadline_s=5.0)
    assert set(got) == {"silo-1", "silo-2"} and time.monotonic() - t0 < 2.0


def test_wait_deadline_and_dead_peers():
    box = inbox()
    box.on_message(keys.weights(RUN, "silo-1"), frame())
    t0 = time.monotonic()
    assert set(box.wait(0, {"silo-1", "silo-2"}, deadline_s=0.3)) == {"silo-1"}
    assert 0.25 < time.monotonic() - t0 < 1.0
    alive = {"silo-1", "silo-2"}
    threading.Timer(0.2, lambda: alive.discard("silo-2")).start()
    t0 = time.monotonic()
    got = box.wait(0, {"silo-1", "silo-2"}, deadline_s=10.0, alive=lambda: set(alive))
    assert set(got) == {"silo-1"} and time.monotonic() - t0 < 1.0
