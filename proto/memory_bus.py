"""``MemoryBus``: the :class:`proto.bus.Bus` inside one process, deterministic.

Several endpoints share one :class:`MemoryHub`; a publish calls every matching subscriber
synchronously, in subscription order, so a seeded run steps identically every time and
gives the same weights as over Zenoh. Liveliness is exact: a token exists from
``declare_alive`` until its endpoint closes.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field

from fedcdl.proto.bus import Bus, Callback, check_timeout
from fedcdl.proto.keys import key_matches


@dataclass
class MemoryHub:
    """The shared medium of several :class:`MemoryBus` endpoints in one process."""

    subscriptions: list[tuple[str, Callback, "MemoryBus"]] = field(default_factory=list)
    tokens: set[str] = field(default_factory=set)
    arrivals: dict[str, int] = field(default_factory=dict)
    lock: threading.RLock = field(default_factory=threading.RLock)
    changed: threading.Condition = field(init=False)

    def __post_init__(self) -> None:
        self.changed = threading.Condition(self.lock)

    def endpoint(self) -> "MemoryBus":
        return MemoryBus(self)


class MemoryBus(Bus):
    """In-process bus: publish calls matching subscribers synchronously, in subscription order."""

    def __init__(self, hub: MemoryHub | None = None) -> None:
        self.hub = hub if hub is not None else MemoryHub()
        self._own_subscriptions: list[tuple[str, Callback, MemoryBus]] = []
        self._own_tokens: set[str] = set()
        self._closed = False
        self.bytes_tx = 0
        self.bytes_rx = 0

    def publish(self, key: str, payload: bytes) -> None:
        if self._closed:
            raise RuntimeError("publish on a closed bus")
        payload = bytes(payload)
        with self.hub.lock:
            targets = [(cb, bus) for pattern, cb, bus in self.hub.subscriptions if key_matches(pattern, key)]
        self.bytes_tx += len(payload)
        for callback, receiver in targets:
            receiver.bytes_rx += len(payload)
            callback(key, payload)

    def subscribe(self, key_expr: str, callback: Callback) -> None:
        if self._closed:
            raise RuntimeError("subscribe on a closed bus")
        entry = (key_expr, callback, self)
        with self.hub.lock:
            self.hub.subscriptions.append(entry)
        self._own_subscriptions.append(entry)

    def declare_alive(self, token_key: str) -> None:
        with self.hub.changed:
            self.hub.tokens.add(token_key)
            self.hub.arrivals[token_key] = self.hub.arrivals.get(token_key, 0) + 1
            self.hub.changed.notify_all()
        self._own_tokens.add(token_key)

    def token_arrivals(self, token_key: str) -> int:
        with self.hub.lock:
            return self.hub.arrivals.get(token_key, 0)

    def alive(self, key_expr: str) -> set[str]:
        with self.hub.lock:
            return {t for t in self.hub.tokens if key_matches(key_expr, t)}

    def wait_for_alive(self, token_keys: Iterable[str], timeout_s: float) -> set[str]:
        wanted = set(token_keys)
        end = time.monotonic() + check_timeout(timeout_s, "wait_for_alive")
        with self.hub.changed:
            while True:
                missing = wanted - self.hub.tokens
                remaining = end - time.monotonic()
                if not missing or remaining <= 0:
                    return missing
                self.hub.changed.wait(remaining)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with self.hub.changed:
            for entry in self._own_subscriptions:
                if entry in self.hub.subscriptions:
                    self.hub.subscriptions.remove(entry)
            self.hub.tokens -= self._own_tokens
            self.hub.changed.notify_all()
