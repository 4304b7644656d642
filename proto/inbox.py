"""The receive side of one stream (one kind of message of one run), around any :class:`Bus`.

``Inbox.on_message`` is the bus callback: it verifies every frame with :func:`proto.wire.decode`,
checks that the key's last chunk names the header's sender, and files the message under
(round, sender), keeping only the latest per pair. Only rounds in
``[current, current + window_rounds]`` are buffered: earlier ones are ``stale_round``,
later ones ``future_round``. A verified frame up to ``horizon_rounds`` ahead (at least the
window; a run passes its length) still says how far its sender has got (``newest``: how a
silo that was away learns the current round); one beyond the horizon changes nothing. Every drop is counted in ``rejected`` by reason and nothing is
ever raised out of the callback (it runs on a transport thread). Memory is bounded by
``max_buffered_bytes`` (frames past it are dropped as ``oversized``) and, structurally, by
(window_rounds + 1) x senders frames.

The round loop calls :meth:`wait` (block until every expected sender has a round-k message,
the deadline passes, or every missing sender has lost its liveliness token), then
:meth:`take` / :meth:`advance`.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable

from fedcdl.proto.keys import last_part
from fedcdl.proto.secret import check_secret
from fedcdl.proto.wire import Limits, Message, WireError, decode, peek_header

ALIVE_POLL_S = 0.05
DEAD_GRACE_S = 0.5  # how long a vanished sender's in-flight message is still waited for


class Inbox:
    def __init__(self, secret: bytes, run: str, kind: str,
                 expected_shapes: dict[str, tuple[str, tuple[int, ...]]] | None = None,
                 limits: Limits = Limits(), window_rounds: int = 2,
                 allowed_senders: set[str] | None = None,
                 max_buffered_bytes: int = 1 << 30, allow_non_finite: bool = False,
                 sender_in_key: bool = True, horizon_rounds: int | None = None,
                 on_accept: Callable[[Message], None] | None = None) -> None:
        if window_rounds < 0:
            raise ValueError("window_rounds must be >= 0")
        self.secret = check_secret(secret)
        self.run = run
        self.kind = kind
        self.expected_shapes = expected_shapes
        self.limits = limits
        self.window_rounds = window_rounds
        self.horizon_rounds = max(window_rounds, horizon_rounds if horizon_rounds is not None else window_rounds)
        self.allowed_senders = set(allowed_senders) if allowed_senders is not None else None
        self.max_buffered_bytes = max_buffered_bytes
        self.allow_non_finite = allow_non_finite
        self.sender_in_key = sender_in_key  # False for keys naming no sender (the global model)
        self.on_accept = on_accept  # called with each accepted message, outside the lock (control streams)
        self.rejected: collections.Counter[str] = collections.Counter()
        self.accepted = 0
        self.bytes_rx = 0  # bytes of accepted frames
        self._cond = threading.Condition()
        self._current = 0
        self._rounds: dict[int, dict[str, Message]] = {}
        self.newest: dict[str, int] = {}  # sender -> newest round seen in a verified message
        self._arrived_ns: dict[tuple[int, str], int] = {}  # (round, sender) -> time.time_ns() it was filed
        self._buffered_bytes = 0

    # ------------------------------------------------------------------ receive path
    def on_message(self, key: str, payload: bytes) -> None:
        """Bus callback; never raises."""
        try:
            self._receive(key, payload)
        except WireError as exc:
            with self._cond:
                self.rejected[exc.reason] += 1
        except Exception:  # a bug must not kill the transport thread; count it
            with self._cond:
                self.rejected["malformed"] += 1

    def _receive(self, key: str, payload: bytes) -> None:
        if not isinstance(payload, bytes):
            # Buffered messages are views over the payload: never over a buffer the caller may
            # reuse (a wire.FrameEncoder's). Both buses hand over bytes; this copy is for others.
            payload = bytes(payload)
        # Cheap, unauthenticated pre-filter: do not spend an HMAC on frames we would drop anyway.
        header = peek_header(payload, self.limits)
        claimed = header.get("round")
        if type(claimed) is int and claimed < self._current:
            raise WireError("stale_round", str(claimed))
        msg = decode(payload, self.secret, limits=self.limits, expected_run=self.run,
                     expected_shapes=self.expected_shapes, allow_non_finite=self.allow_non_finite)
        if msg.kind != self.kind:
            raise WireError("wrong_kind", msg.kind)
        if self.sender_in_key and last_part(key) != msg.sender:
            raise WireError("wrong_sender", f"{msg.sender!r} on key {key!r}")
        if self.allowed_senders is not None and msg.sender not in self.allowed_senders:
            raise WireError("wrong_sender", msg.sender)
        size = len(payload)
        with self._cond:
            if msg.round > self._current + self.horizon_rounds:
                raise WireError("future_round", f"{msg.round} is beyond the run's horizon")
            # A verified message tells how far its sender has got, even if it is too far ahead
            # to buffer: a silo that fell behind (rejoin, SIGCONT) learns the current round.
            if msg.round > self.newest.get(msg.sender, -1):
                self.newest[msg.sender] = msg.round
                self._cond.notify_all()
            self._check_window(msg.round)
            box = self._rounds.setdefault(msg.round, {})
            previous = box.get(msg.sender)
            freed = previous.nbytes if previous is not None else 0
            if self._buffered_bytes - freed + size > self.max_buffered_bytes:
                raise WireError("oversized", "inbox buffer full")
            box[msg.sender] = msg
            self._arrived_ns[(msg.round, msg.sender)] = time.time_ns()
            self._buffered_bytes += size - freed
            self.accepted += 1
            self.bytes_rx += size
            self._cond.notify_all()
        if self.on_accept is not None:
            self.on_accept(msg)

    def _check_window(self, round_: int) -> None:
        if round_ < self._current:
            raise WireError("stale_round", str(round_))
        if round_ > self._current + self.window_rounds:
            raise WireError("future_round", str(round_))

    # ------------------------------------------------------------------ round loop side
    @property
    def current_round(self) -> int:
        return self._current

    @property
    def buffered_bytes(self) -> int:
        with self._cond:
            return self._buffered_bytes

    def newest_round(self, senders: set[str] | None = None) -> int:
        """The newest round any of ``senders`` (default: anyone) was seen in; -1 if none."""
        with self._cond:
            rounds = [r for s, r in self.newest.items() if senders is None or s in senders]
        return max(rounds, default=-1)

    def advance(self, round_: int) -> None:
        """Make ``round_`` the current round and free every buffered earlier round."""
        with self._cond:
            self._current = max(self._current, round_)
            for old in [r for r in self._rounds if r < self._current]:
                self._buffered_bytes -= sum(m.nbytes for m in self._rounds.pop(old).values())
            for key in [key for key in self._arrived_ns if key[0] < self._current]:
                del self._arrived_ns[key]
            self._cond.notify_all()

    def arrival_ns(self, round_: int, sender: str) -> int | None:
        """When (this host's wall clock, ns) ``sender``'s round-``round_`` message was verified
        and filed; None when it is not (or no longer) here."""
        with self._cond:
            return self._arrived_ns.get((round_, sender))

    def messages(self, round_: int) -> dict[str, Message]:
        """A snapshot of what has arrived for ``round_`` (sender -> message)."""
        with self._cond:
            return dict(self._rounds.get(round_, {}))

    def take(self, round_: int) -> dict[str, Message]:
        """Remove and return every message of ``round_``."""
        with self._cond:
            box = self._rounds.pop(round_, {})
            self._buffered_bytes -= sum(m.nbytes for m in box.values())
            return box

    def wait(self, round_: int, senders: set[str], deadline_s: float,
             alive: Callable[[], set[str]] | None = None) -> dict[str, Message]:
        """Block until each of ``senders`` has a round-``round_`` message; return those present.

        Returns early when ``deadline_s`` seconds (from the call) have passed, or when no
        missing sender is alive (``alive()`` returns the live sender names; polled every
        50 ms outside the inbox lock). Messages stay buffered; call :meth:`take` to free them.
        """
        end = time.monotonic() + max(0.0, deadline_s)
        senders = set(senders)
        next_alive_check = 0.0
        dead_since: float | None = None
        while True:
            with self._cond:
                box = self._rounds.get(round_, {})
                got = {s: box[s] for s in senders if s in box}
                # a sender already past this round will never send it: stop waiting for it
                moved_on = {s for s in senders if s not in got and self.newest.get(s, -1) > round_}
                if len(got) + len(moved_on) == len(senders):
                    return got
                now = time.monotonic()
                if now >= end:
                    return got
                if alive is None or now < next_alive_check:
                    wake = end if alive is None else min(end, next_alive_check)
                    self._cond.wait(min(ALIVE_POLL_S, max(0.0, wake - now)))
                    continue
            missing = senders - got.keys() - moved_on
            try:
                live = alive()
            except Exception:
                live = missing  # cannot tell: keep waiting until the deadline
            next_alive_check = time.monotonic() + ALIVE_POLL_S
            if missing.isdisjoint(live):
                # A peer that published and then left: its token can vanish before its last
                # message has made it from the transport queue into the inbox. Give it a moment.
                if dead_since is None:
                    dead_since = time.monotonic()
                elif time.monotonic() - dead_since >= DEAD_GRACE_S:
                    with self._cond:  # a last look
                        box = self._rounds.get(round_, {})
                        return {s: box[s] for s in senders if s in box}
                next_alive_check = time.monotonic() + min(ALIVE_POLL_S, DEAD_GRACE_S / 4)
            else:
                dead_since = None
