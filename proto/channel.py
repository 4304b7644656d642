"""One process's end of a run's message streams, around any :class:`proto.bus.Bus`.

What every role needs from the wire, in one place and outside the algorithms: signing and
encoding (:func:`proto.wire.encode`), counting bytes and time, keeping the last frame of
each key so it can be sent again to a peer that comes back, the receiving inboxes
(:class:`proto.inbox.Inbox`), and, with ``--emulate-wan``, holding what arrived until its
delay-model arrival time.
"""

from __future__ import annotations

import collections
import random
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fedcdl.proto.bus import Bus
from fedcdl.proto.inbox import Inbox
from fedcdl.proto.liveness import Liveness
from fedcdl.proto.secret import check_secret
from fedcdl.proto.wire import Message, WireError, encode, peek_header

KEEP_FRAMES = 2  # frames kept per key for republish()
WAN_HOLD_TOLERANCE_S = 0.5
"""How much longer than its link's model delay a message may be held (clock skew between
hosts); a sender clock further ahead than that is not believed."""


@dataclass
class Sent:
    """What one :meth:`Channel.send` cost."""

    nbytes: int
    t_encode: float
    t_publish: float


@dataclass
class Gathered:
    """What one :meth:`Channel.gather` returned: the messages by sender, and its cost."""

    messages: dict[str, Message] = field(default_factory=dict)
    t_wait: float = 0.0       # waiting for the messages, WAN hold included
    t_hold: float = 0.0       # of which: the emulated WAN's hold
    nbytes: int = 0           # frame bytes of the messages returned
    t_transfer: float = 0.0   # of t_wait: while the message waited for longest was in flight (Channel.transfer)
    t_flight: float = float("nan")  # mean over the messages: arrival - send, seconds (nan: none arrived)


@dataclass(frozen=True)
class EmulatedWan:
    """What the emulated WAN does to what arrives: the delay model's transit time of each
    link (``transit_ms(sender)``), plus a latency every link gets, and losses: each weight
    message is lost with probability ``loss``, decided by (seed, receiver, sender, round) so
    a run loses the same messages every time."""

    transit_ms: Callable[[str], float]
    extra_latency_ms: float = 0.0
    loss: float = 0.0
    seed: int = 0

    def delay_s(self, sender: str) -> float:
        return (self.transit_ms(sender) + self.extra_latency_ms) / 1e3

    def lost(self, receiver: str, sender: str, round_k: int) -> bool:
        if self.loss <= 0.0:
            return False
        return random.Random(f"{self.seed}/{receiver}/{sender}/{round_k}").random() < self.loss


class Channel:
    """Send signed messages as ``sender`` and gather the run's messages by round.

    ``wan``: the emulated WAN of the links into us (None: messages count when they land).
    """

    def __init__(self, bus: Bus, secret: bytes, run_id: str, sender: str, wan: EmulatedWan | None = None,
                 clock: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep, mac: str | None = None) -> None:
        self.bus = bus
        self.mac = mac  # the MAC this sender signs with (receivers verify either); None: the wire's default
        self.secret = check_secret(secret)
        self.run_id = run_id
        self.sender = sender
        self.wan = wan
        self.clock = clock
        self.sleep = sleep
        self.lost = 0  # weight messages the emulated WAN dropped
        self._last: dict[str, collections.deque[bytes]] = {}  # key -> its last KEEP_FRAMES frames

    # ------------------------------------------------------------------ send side
    def send(self, key: str, kind: str, round_k: int, tensors: dict[str, np.ndarray], *, samples: int = 0,
             codec: str = "raw", meta: dict[str, Any] | None = None, clock_ns: int | None = None) -> Sent:
        """Encode, sign and publish one message; it is kept as ``key``'s last frame."""
        start = self.clock()
        message = Message(kind=kind, run=self.run_id, round=round_k, sender=self.sender,
                          clock_ns=time.time_ns() if clock_ns is None else clock_ns, samples=samples,
                          tensors=tensors, codec=codec, meta=dict(meta or {}))
        data = encode(message, self.secret, mac=self.mac)
        t_encode = self.clock() - start
        start = self.clock()
        self._last.setdefault(key, collections.deque(maxlen=KEEP_FRAMES)).append(data)
        self.bus.publish(key, data)
        return Sent(len(data), t_encode, self.clock() - start)

    def republish(self, keys_: Iterable[str] | None = None, frames: int = 1) -> None:
        """Send the last ``frames`` frames of each key again, oldest first (all keys by
        default): a peer that was away never got them, and Zenoh does not replay. Two frames
        cover a link that was down across one of our rounds (the receiver drops what it has
        moved past as stale)."""
        if not 1 <= frames <= KEEP_FRAMES:
            raise ValueError(f"frames: 1 to {KEEP_FRAMES}, not {frames}")
        for key in list(self._last) if keys_ is None else keys_:
            for data in list(self._last.get(key, ()))[-frames:]:
                self.bus.publish(key, data)

    # ------------------------------------------------------------------ receive side
    def inbox(self, key_exprs: str | Iterable[str], kind: str, *,
              admit_round: Callable[[int], bool] | None = None, lossy: bool = False, **inbox_args: Any) -> Inbox:
        """Subscribe ``key_exprs`` (one or several) into a new :class:`Inbox` for ``kind``.

        ``admit_round``: frames claiming a round it refuses are dropped before verification
        (the observer keeps evaluation rounds only); the claim is checked again when decoded.
        ``lossy``: the emulated WAN may lose these frames (weights, not control traffic)."""
        inbox = Inbox(self.secret, self.run_id, kind=kind, **inbox_args)
        exprs = [key_exprs] if isinstance(key_exprs, str) else list(key_exprs)
        loses = lossy and self.wan is not None and self.wan.loss > 0
        if admit_round is None and not loses:
            for key_expr in exprs:
                self.bus.subscribe(key_expr, inbox.on_message)
            return inbox

        def admit(key: str, payload: bytes) -> None:
            try:
                header = peek_header(payload)
            except WireError:
                header = {}
            claimed, sender = header.get("round"), header.get("sender")
            if isinstance(claimed, int):
                if admit_round is not None and not admit_round(claimed):
                    return
                if loses and isinstance(sender, str) and self.wan.lost(self.sender, sender, claimed):
                    self.lost += 1
                    return
            inbox.on_message(key, payload)

        for key_expr in exprs:
            self.bus.subscribe(key_expr, admit)
        return inbox

    def gather(self, inbox: Inbox, round_k: int, senders: set[str], deadline_s: float,
               alive: Callable[[], set[str]] | None = None, hold: bool = True) -> Gathered:
        """Round-``round_k`` messages of ``senders`` (until the deadline, or until every missing
        sender is gone), then the emulated WAN's hold. Senders a :class:`Liveness` knows to be
        long gone are not waited for at all."""
        start = self.clock()
        if isinstance(alive, Liveness):
            senders = set(senders) - alive.settled_dead()
            alive = alive.polled()
        messages = inbox.wait(round_k, senders, deadline_s, alive=alive)
        held = self.hold_wan(messages.values()) if hold else 0.0
        waited = self.clock() - start
        transfer, flight = self.transfer(inbox, messages.values(), waited)
        return Gathered(messages, waited, held, sum(m.nbytes for m in messages.values()), transfer, flight)

    def transfer(self, inbox: Inbox, messages: Iterable[Message], waited_s: float) -> tuple[float, float]:
        """(transfer + receive within a wait of ``waited_s``, mean flight) of ``messages``, in s.

        A message's flight is its arrival (filed in ``inbox``, verified: this host's wall clock)
        minus its send stamp (``clock_ns``: the sender's wall clock as it began encoding), held
        to the emulated WAN's arrival time where one is emulated. The wait ends when the last
        message arrives, so the part of it spent in transfer is that message's flight, at most
        the whole wait; the rest is waiting for the sender. On one host both stamps are one
        clock; across hosts the flight includes the offset between their clocks (nan when
        nothing arrived)."""
        flights = []
        for message in messages:
            arrived_ns = inbox.arrival_ns(message.round, message.sender)
            if arrived_ns is None:
                continue
            if self.wan is not None:
                arrived_ns = max(arrived_ns, message.clock_ns + int(self.wan.delay_s(message.sender) * 1e9))
            flights.append((arrived_ns, (arrived_ns - message.clock_ns) / 1e9))
        if not flights:
            return 0.0, float("nan")
        last_flight = max(flights)[1]
        return min(max(last_flight, 0.0), max(waited_s, 0.0)), sum(f for _, f in flights) / len(flights)

    def hold_wan(self, messages: Iterable[Message]) -> float:
        """With WAN emulation, sleep until the last message's delay-model arrival time.

        A message sent at sender clock t over a link of transit delay d arrives at t + d; on
        one machine the bytes are already here, so the receiver waits out the difference,
        never more than d + WAN_HOLD_TOLERANCE_S whatever the sender's clock says. Returns
        the seconds held (0 when emulation is off)."""
        if self.wan is None:
            return 0.0
        now = time.time()
        hold = 0.0
        for message in messages:
            transit_s = self.wan.delay_s(message.sender)
            arrival_s = message.clock_ns / 1e9 + transit_s
            hold = max(hold, min(arrival_s - now, transit_s + WAN_HOLD_TOLERANCE_S))
        if hold > 0:
            self.sleep(hold)
        return max(0.0, hold)

