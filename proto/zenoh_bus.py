"""``ZenohBus``: the :class:`proto.bus.Bus` over one Eclipse Zenoh session per process.

Facts this module is built on (measured with eclipse-zenoh 1.x on loopback):

- Open sessions only in processes started with multiprocessing ``spawn``: a session opened
  before a ``fork`` hangs the child. Close every session in ``finally``: its callback
  threads keep the interpreter alive.
- Multicast scouting is always off; endpoints are explicit (``tcp/127.0.0.1:PORT``). Peers
  do not relay for each other: a silo must connect to each in-neighbour (or all use a
  router; a Python session in ``mode: "router"`` is a fine local router, :func:`run_router`).
  Gossip scouting is off in peer mode, so the links are exactly the overlay's.
- Weights are published reliable with ``CongestionControl.BLOCK`` (``DROP``, the default,
  loses large messages); one :class:`zenoh.Publisher` per key, declared once and reused.
- Zenoh drops what is published before a matching subscriber is known: use
  :meth:`ZenohBus.wait_subscribers` / :meth:`ZenohBus.wait_for_alive` before the first
  publish (see the module's readiness protocol below).
- Receive queues are bounded (``FifoChannel(rx_queue)`` drained by one dispatcher thread per
  subscription; a full queue back-pressures the sender instead of growing memory).
- Shared memory (on in the wheel) roughly halves latency for 1-3 MB messages on one host;
  the pool must be larger than the biggest message or Zenoh silently falls back to copying
  through the socket. ``Publisher.matching_status`` is a ``MatchingStatus`` object (always
  truthy): read ``.matching``.
- Liveliness tokens of a killed process vanish within milliseconds (the TCP link breaks);
  a hung (SIGSTOPped) one only when the lease expires: ``lease_ms`` is configurable.

Readiness protocol for a round loop: (1) ``subscribe`` to everything you receive, (2) only
then ``declare_alive`` (declarations of one session travel in order on a link, so a peer
that sees your token also knows your subscriptions), (3) ``wait_for_alive`` on the tokens of
every peer you publish to and expect from, (4) publish round 0.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import socket
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field

import zenoh

from fedcdl.proto.bus import Bus, Callback, check_timeout
from fedcdl.proto.keys import key_matches
from fedcdl.proto.ports import (PORTS_ENV, _ports_free, ephemeral_port_floor, free_port_range,  # noqa: F401
                                free_tcp_port, loopback, port_window)

log = logging.getLogger(__name__)

MODES = ("peer", "client", "router")


@dataclass(frozen=True)
class ZenohConfig:
    """One Zenoh session's settings; :meth:`to_zenoh` turns it into a ``zenoh.Config``."""

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    shared_memory: bool = True
    shm_pool_bytes: int = 64 * 2**20  # > 2 x the largest message (25 MB models fit)
    shm_threshold_bytes: int = 3072
    lease_ms: int = 3000  # a hung peer's token vanishes after about this long
    keep_alive: int = 4  # keep-alive messages per lease period
    gossip: bool = False  # peer mode: learn about (and link to) peers of peers
    connect_timeout_ms: int = 10_000  # how long open() waits for the connect endpoints
    connect_blocking: bool = True  # fail open() when the endpoints are not reachable by then; False: retry in the background
    connect_retry_ms: int = 100  # first retry period for endpoints not up yet
    rx_queue: int = 16  # frames buffered per subscription before back-pressure
    extra: tuple[tuple[str, str], ...] = field(default=())  # (json5 key, json5 value) escapes

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"zenoh mode {self.mode!r}: expected one of {MODES}")
        for endpoint in (*self.listen, *self.connect):
            if "/" not in endpoint:
                raise ValueError(f"zenoh endpoint {endpoint!r}: expected e.g. tcp/127.0.0.1:7447")
        if self.mode == "client" and not self.connect:
            raise ValueError("zenoh client mode needs at least one connect endpoint (a router)")
        if self.lease_ms < 100 or self.keep_alive < 1 or self.rx_queue < 1:
            raise ValueError("lease_ms >= 100, keep_alive >= 1 and rx_queue >= 1 required")

    def to_zenoh(self) -> zenoh.Config:
        conf = zenoh.Config()
        settings = {
            "mode": self.mode,
            "scouting/multicast/enabled": False,
            "scouting/gossip/enabled": self.gossip and self.mode != "client",
            "listen/endpoints": list(self.listen),
            "connect/endpoints": list(self.connect),
            "connect/timeout_ms": self.connect_timeout_ms if self.connect else 0,
            "connect/exit_on_failure": bool(self.connect) and self.connect_blocking,
            "connect/retry": {"period_init_ms": self.connect_retry_ms,
                              "period_max_ms": max(self.connect_retry_ms, 1000),
                              "period_increase_factor": 2},
            "transport/link/tx/lease": self.lease_ms,
            "transport/link/tx/keep_alive": self.keep_alive,
            "transport/shared_memory/enabled": self.shared_memory,
        }
        if self.shared_memory:
            settings["transport/shared_memory/transport_optimization/pool_size"] = self.shm_pool_bytes
            settings["transport/shared_memory/transport_optimization/message_size_threshold"] = \
                self.shm_threshold_bytes
        for key, value in settings.items():
            conf.insert_json5(key, json.dumps(value))
        for key, value in self.extra:
            conf.insert_json5(key, value)
        return conf


CONNECT_WAIT_MS = 2_000    # a session waits this long for its first links at open; the rest come in the background


SHM_POOL_MESSAGES = 4        # weight messages a process's shared-memory pool holds at once
SHM_POOL_MIN_BYTES = 4 * 2**20
SHM_MESSAGE_SLACK_BYTES = 64 * 2**10  # a frame's header and tensor names beside its floats


def shm_pool_bytes(bus, message_bytes: int = 0) -> int:
    """The shared-memory pool of one process: ``[bus] shm_pool_mb`` when set, else room for
    :data:`SHM_POOL_MESSAGES` of the run's weight messages (``message_bytes`` each; unknown:
    the 64 MiB default). Zenoh touches its whole pool and every peer on the host maps it, so a
    64 MiB pool for 1.26 MB messages was most of a silo's memory after its activations; a message
    that finds the pool full goes over TCP instead."""
    if bus.shm_pool_mb:
        return int(bus.shm_pool_mb * 2**20)
    if message_bytes <= 0:
        return ZenohConfig.shm_pool_bytes
    pool = SHM_POOL_MESSAGES * (message_bytes + SHM_MESSAGE_SLACK_BYTES)
    return max(SHM_POOL_MIN_BYTES, -(-pool // 2**20) * 2**20)


def session_config(bus, role: str, silo_id: int | None = None, sources: list[int] | None = None,
                   message_bytes: int = 0) -> ZenohConfig:
    """The Zenoh session settings of one process of a run, from its ``[bus]`` settings;
    ``message_bytes``: the size of the run's weight messages (sizes the shared-memory pool).

    Peer mode: the coordinator listens on ``base_port``, silo i on ``base_port + 1 + i``;
    silo i connects to the coordinator and to each in-neighbour (peers do not relay, so the
    in-neighbour's messages must reach us on a direct link). Client mode: connect to the routers.
    """
    # connecting never blocks start-up: a peer that is not up yet (or never comes) is retried in
    # the background, and the join deadline decides who is in the run
    common = {"shared_memory": bus.shared_memory, "shm_pool_bytes": shm_pool_bytes(bus, message_bytes),
              "lease_ms": bus.lease_ms, "connect_timeout_ms": CONNECT_WAIT_MS,
              "connect_blocking": False}
    if bus.zenoh_mode == "client":
        return ZenohConfig(mode="client", connect=tuple(bus.routers), **common)
    if role == "coordinator":
        return ZenohConfig(mode="peer", listen=(bus.coordinator_endpoint(),), **common)
    assert silo_id is not None
    connect = [bus.coordinator_endpoint()] + [bus.silo_endpoint(j) for j in sorted(sources or [])]
    return ZenohConfig(mode="peer", listen=(bus.silo_endpoint(silo_id),), connect=tuple(connect), **common)


def log_zenoh_warnings() -> None:
    """Zenoh's own warnings (a link closed, a lease expired, a connect failing) into this
    process's stderr, plain text (its log is a file), or what RUST_LOG asks for. Two are
    expected and left out: gossip is off on purpose, and a peer opening before its
    neighbours listen is what start-up looks like (open() waits for them). Once per
    process; later calls are no-ops."""
    os.environ.setdefault("NO_COLOR", "1")
    with contextlib.suppress(Exception):  # a second initialisation raises
        zenoh.init_log_from_env_or("warn,zenoh::net::routing::hat::peer=error,"
                                   "zenoh::net::runtime::orchestrator=error")


class ZenohBus(Bus):
    """One Zenoh session. Thread-safe: publish from any thread; callbacks run on dispatcher threads."""

    def __init__(self, config: ZenohConfig = ZenohConfig()) -> None:
        self.config = config
        self._lock = threading.RLock()
        self._session = zenoh.open(config.to_zenoh())
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._subscribers: list[zenoh.Subscriber] = []
        self._threads: list[threading.Thread] = []
        self._tokens: dict[str, zenoh.LivelinessToken] = {}
        self._alive_watch: dict[str, zenoh.Subscriber] = {}
        self._alive: set[str] = set()
        self._arrivals: dict[str, int] = {}  # token key -> PUT samples heard (declarations)
        self._alive_version = 0  # moves with every change to _alive or _arrivals (alive_version)
        self._alive_changed = threading.Condition(self._lock)
        self._closed = False
        self.bytes_tx = 0
        self.bytes_rx = 0

    @property
    def session(self) -> zenoh.Session:
        return self._session

    # ------------------------------------------------------------------ publish
    def _publisher(self, key: str) -> zenoh.Publisher:
        with self._lock:
            if self._closed:
                raise RuntimeError("publish on a closed bus")
            pub = self._publishers.get(key)
            if pub is None:
                pub = self._session.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.BLOCK,
                    reliability=zenoh.Reliability.RELIABLE)
                self._publishers[key] = pub
            return pub

    def declare_publisher(self, key: str) -> None:
        """Declare the publisher of ``key`` ahead of the first publish (lets peers match it)."""
        self._publisher(key)

    def publish(self, key: str, payload: bytes | bytearray | memoryview) -> None:
        """Send ``payload``; it is copied into Zenoh before this returns, so the caller may
        reuse its buffer at once (:class:`proto.wire.FrameEncoder` does).

        ``bytes`` and ``bytearray`` go to Zenoh as they are (zenoh-python copies either
        one into its own buffer: measured 0.08 and 0.16 ms per 1.26 MB; it takes no other
        buffer type, so a memoryview is copied to ``bytes`` first)."""
        if not isinstance(payload, (bytes, bytearray)):
            payload = bytes(payload)
        self._publisher(key).put(payload)
        self.bytes_tx += len(payload)

    def has_subscribers(self, key: str) -> bool:
        """Whether some subscriber matching ``key`` is known to this session."""
        return bool(self._publisher(key).matching_status.matching)

    def wait_subscribers(self, keys: Iterable[str], timeout_s: float) -> bool:
        """Wait until each key in ``keys`` has at least one known matching subscriber."""
        end = time.monotonic() + timeout_s
        pending = list(keys)
        while pending:
            pending = [k for k in pending if not self.has_subscribers(k)]
            if not pending:
                return True
            if time.monotonic() >= end:
                return False
            time.sleep(0.01)
        return True

    # ------------------------------------------------------------------ subscribe
    def subscribe(self, key_expr: str, callback: Callback) -> None:
        with self._lock:
            if self._closed:
                raise RuntimeError("subscribe on a closed bus")
            sub = self._session.declare_subscriber(
                key_expr, zenoh.handlers.FifoChannel(self.config.rx_queue))
            thread = threading.Thread(target=self._dispatch, args=(sub, callback),
                                      name=f"zenoh-rx {key_expr}", daemon=True)
            self._subscribers.append(sub)
            self._threads.append(thread)
        thread.start()

    def _dispatch(self, sub: zenoh.Subscriber, callback: Callback) -> None:
        handler = sub.handler
        while True:
            try:
                sample = handler.recv()
            except Exception:  # ZError: channel empty and closed (undeclared)
                return
            if sample.kind != zenoh.SampleKind.PUT:
                continue
            # One copy out of Zenoh's buffer (or its shared-memory segment): zenoh-python 1.10
            # offers no zero-copy view (ZBytes and ZShm have no buffer protocol); decode then
            # makes views over these bytes, so this is the only copy on the receive side.
            payload = sample.payload.to_bytes()
            self.bytes_rx += len(payload)
            try:
                callback(str(sample.key_expr), payload)
            except Exception:  # a callback must not kill the receive thread
                log.exception("bus callback failed on %s", sample.key_expr)

    # ------------------------------------------------------------------ liveliness
    def declare_alive(self, token_key: str) -> None:
        with self._lock:
            if token_key not in self._tokens:
                self._tokens[token_key] = self._session.liveliness().declare_token(token_key)

    def watch_alive(self, key_expr: str, timeout_s: float = 1.0) -> None:
        """Track the tokens under ``key_expr`` (history included); seeded by a liveliness get."""
        with self._lock:
            if key_expr in self._alive_watch or self._closed:
                return

            def on_change(sample: zenoh.Sample) -> None:
                key = str(sample.key_expr)
                with self._alive_changed:
                    if sample.kind == zenoh.SampleKind.PUT:
                        self._alive.add(key)
                        self._arrivals[key] = self._arrivals.get(key, 0) + 1
                    else:
                        self._alive.discard(key)
                    self._alive_version += 1
                    self._alive_changed.notify_all()

            self._alive_watch[key_expr] = self._session.liveliness().declare_subscriber(
                key_expr, on_change, history=True)
        self._query_alive(key_expr, timeout_s)

    def _query_alive(self, key_expr: str, timeout_s: float) -> None:
        """Ask the network which tokens exist now (a liveliness get) and record them."""
        replies = self._session.liveliness().get(key_expr, timeout=timeout_s)
        for reply in replies:
            ok = reply.ok
            if ok is not None:
                with self._alive_changed:
                    self._alive.add(str(ok.key_expr))
                    self._alive_version += 1
                    self._alive_changed.notify_all()

    def refresh_alive(self, key_expr: str, timeout_s: float = 1.0) -> None:
        """Replace the tracked tokens under ``key_expr`` with a fresh liveliness get's answer.

        Under load a token's DELETE can be lost, or a get reply can land after it and put the
        token back; a snapshot taken when no token is being declared (the end of a run) is exact."""
        if not self._watched(key_expr):
            self.watch_alive(key_expr, timeout_s)
            return
        replies = self._session.liveliness().get(key_expr, timeout=timeout_s)
        now = {str(reply.ok.key_expr) for reply in replies if reply.ok is not None}
        with self._alive_changed:
            self._alive = {k for k in self._alive if not key_matches(key_expr, k)} | now
            self._alive_version += 1
            self._alive_changed.notify_all()

    def _watched(self, key_expr: str) -> bool:
        return any(zenoh.KeyExpr(w).includes(zenoh.KeyExpr(key_expr)) for w in self._alive_watch)

    def alive_version(self) -> int:
        with self._lock:
            return self._alive_version

    def token_arrivals(self, token_key: str) -> int:
        with self._lock:  # a counted token is watched already: skip the key-expression check
            count = self._arrivals.get(token_key)
        if count is not None:
            return count
        if not self._watched(token_key):
            self.watch_alive(token_key)
        with self._lock:
            return self._arrivals.get(token_key, 0)

    def alive(self, key_expr: str) -> set[str]:
        if not self._watched(key_expr):
            self.watch_alive(key_expr)
        with self._lock:
            return {k for k in self._alive if key_matches(key_expr, k)}

    def wait_for_alive(self, token_keys: Iterable[str], timeout_s: float) -> set[str]:
        """Wait until every key in ``token_keys`` holds a token; return those still missing."""
        wanted = set(token_keys)
        timeout_s = check_timeout(timeout_s, "wait_for_alive")
        for key in wanted:
            if not self._watched(key):
                self.watch_alive(key, timeout_s=min(1.0, timeout_s))
        end = time.monotonic() + timeout_s
        next_query = time.monotonic() + 1.0
        while True:
            with self._alive_changed:
                missing = wanted - self._alive
                remaining = end - time.monotonic()
                if not missing or remaining <= 0:
                    return missing
                self._alive_changed.wait(min(0.05, remaining))
            if time.monotonic() >= next_query:
                # Under heavy load a token declared while our subscriber was being set up can
                # be missed by its history; ask again, about once a second, until it shows.
                for key in missing:
                    self._query_alive(key, timeout_s=0.5)
                next_query = time.monotonic() + 1.0

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            entities = [*self._tokens.values(), *self._alive_watch.values(), *self._subscribers,
                        *self._publishers.values()]
        for entity in entities:
            try:
                entity.undeclare()
            except Exception:
                pass
        try:
            self._session.close()
        finally:
            for thread in self._threads:
                if thread is not threading.current_thread():
                    thread.join(timeout=2.0)


def run_router(listen: list[str], stop: threading.Event | None = None,
               config: ZenohConfig | None = None, connect: Iterable[str] = (),
               extra: Iterable[tuple[str, str]] = ()) -> None:
    """Run a router-mode session on ``listen`` until ``stop`` is set or SIGTERM/SIGINT arrives.

    ``connect``: other routers to mesh with (one router per host). They may start later or
    restart: the router keeps retrying in the background instead of failing at start.
    ``extra``: (json5 key, json5 value) settings, e.g. the ``transport/link/tls/...`` keys.
    Signal handlers are installed only when called from the main thread. The session is
    closed in ``finally``.
    """
    stop = stop if stop is not None else threading.Event()
    connect = tuple(connect)
    config = config or ZenohConfig(mode="router", listen=tuple(listen), connect=connect,
                                   extra=((("connect/exit_on_failure", "false"),) if connect else ())
                                   + tuple(extra))
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGTERM, signal.SIGINT):
            previous[signum] = signal.signal(signum, lambda *_: stop.set())
    session = zenoh.open(config.to_zenoh())
    try:
        while not stop.wait(0.1):
            pass
    finally:
        session.close()
        for signum, handler in previous.items():
            signal.signal(signum, handler)
