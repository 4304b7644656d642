"""The transport interface: publish bytes on a key, subscribe to keys, liveliness, close.

Two implementations share this contract, every method included: ``proto.memory_bus.MemoryBus``
(one process, deterministic, for algorithm tests and quick sweeps) and
``proto.zenoh_bus.ZenohBus`` (one Zenoh session per process). Algorithms never see a bus;
the round loop talks to it through :class:`proto.channel.Channel`. Delivery order per
publisher is preserved; callbacks may run on a transport thread, so what they touch must
be thread-safe (see :class:`proto.inbox.Inbox`). Both count the payload bytes they send
(``bytes_tx``, once per publish) and hand to callbacks (``bytes_rx``, once per delivery).
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Iterable

Callback = Callable[[str, bytes], None]


class Bus(abc.ABC):
    """A publish/subscribe transport carrying opaque byte payloads."""

    bytes_tx: int = 0
    bytes_rx: int = 0

    @abc.abstractmethod
    def publish(self, key: str, payload: bytes) -> None:
        """Send ``payload`` on ``key``; returns once handed to the transport (blocking on congestion)."""

    @abc.abstractmethod
    def subscribe(self, key_expr: str, callback: Callback) -> None:
        """Call ``callback(key, payload)`` for every message on a key matching ``key_expr``."""

    @abc.abstractmethod
    def declare_alive(self, token_key: str) -> None:
        """Hold a liveliness token on ``token_key`` until :meth:`close`."""

    @abc.abstractmethod
    def alive(self, key_expr: str) -> set[str]:
        """Keys of the liveliness tokens currently held under ``key_expr``."""

    @abc.abstractmethod
    def wait_for_alive(self, token_keys: Iterable[str], timeout_s: float) -> set[str]:
        """Wait until every key in ``token_keys`` holds a token, at most ``timeout_s``
        (finite); returns the keys still missing."""

    @abc.abstractmethod
    def token_arrivals(self, token_key: str) -> int:
        """How many times a token on ``token_key`` has been declared, as this endpoint heard it
        (watching it if not yet). A count that moved means its holder came back, even when it
        went and returned between two looks at :meth:`alive` (a fast restart)."""

    def alive_version(self) -> int | None:
        """A number that changes whenever what :meth:`alive` and :meth:`token_arrivals` answer
        may have changed (a token declared or gone, a liveliness get answered), so that a caller
        polling them can keep its last reading until it moves; None where the bus keeps no such
        number (every look then reads afresh)."""
        return None

    def refresh_alive(self, key_expr: str, timeout_s: float = 1.0) -> None:
        """Re-read which tokens under ``key_expr`` exist now, dropping any whose going-away
        event was lost. A no-op where :meth:`alive` is exact (the in-memory bus)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the session; idempotent."""

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def check_timeout(timeout_s: float, what: str) -> float:
    """A wait's bound must be a finite number of seconds >= 0: no wait is unbounded."""
    value = float(timeout_s)
    if not 0.0 <= value < float("inf"):
        raise ValueError(f"{what}: timeout must be finite and >= 0 s, got {timeout_s!r}")
    return value
