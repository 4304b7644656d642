"""Inbox: verification, latest per (sender, round), round window, bounded memory, wait()."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from fedcdl.proto import keys
from fedcdl.proto.memory_bus import MemoryHub
from fedcdl.proto.inbox import Inbox
from fedcdl.proto.wire import Message, encode, expected_shapes_of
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


class FakeClock:
    """An injected ``time.monotonic`` for :mod:`proto.inbox`: each reading moves it 0.05 s on."""

    def __init__(self) -> None:
        self.now = 0.0

    def monotonic(self) -> float:
        self.now += 0.05
        return self.now


# The waits below are given deadlines far beyond the test's own timeout: when they return,
# it is because the awaited event happened, never because the deadline ran out.
@pytest.mark.timeout(20)
def test_wait_returns_when_all_arrive():
    box = inbox()
    hub = MemoryHub()
    rx, tx = hub.endpoint(), hub.endpoint()
    rx.subscribe(keys.weights_all(RUN), box.on_message)
    waiting = threading.Event()

    def alive() -> set[str]:  # called only from inside wait(): the wait has begun
        waiting.set()
        return {"silo-1", "silo-2"}

    def send():
        assert waiting.wait(10)
        for s in ("silo-1", "silo-2"):
            tx.publish(keys.weights(RUN, s), frame(sender=s))

    sender = threading.Thread(target=send)
    sender.start()
    got = box.wait(0, {"silo-1", "silo-2"}, deadline_s=3600.0, alive=alive)
    sender.join(10)
    assert waiting.is_set() and set(got) == {"silo-1", "silo-2"}


def test_wait_returns_at_its_deadline_and_not_before(monkeypatch):
    from fedcdl.proto import inbox as proto_inbox

    clock = FakeClock()
    monkeypatch.setattr(proto_inbox, "time", clock)
    box = inbox()
    box.on_message(keys.weights(RUN, "silo-1"), frame())
    assert set(box.wait(0, {"silo-1", "silo-2"}, deadline_s=0.5)) == {"silo-1"}
    assert 0.5 <= clock.now < 0.5 + 0.2  # it stopped at the deadline, on the injected clock
    clock.now = 0.0
    assert set(box.wait(0, {"silo-1"}, deadline_s=0.5)) == {"silo-1"}  # all present: at once
    assert clock.now < 0.2


@pytest.mark.timeout(20)
def test_wait_stops_for_a_peer_that_lost_its_token():
    box = inbox()
    box.on_message(keys.weights(RUN, "silo-1"), frame())
    calls = []

    def alive() -> set[str]:  # silo-2 is alive at the first look, gone from the second on
        calls.append(1)
        return {"silo-1", "silo-2"} if len(calls) == 1 else {"silo-1"}

    got = box.wait(0, {"silo-1", "silo-2"}, deadline_s=3600.0, alive=alive)
    assert set(got) == {"silo-1"} and len(calls) >= 2
