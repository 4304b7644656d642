"""ZenohBus with real processes over real Zenoh on loopback (spawn, free ports, bounded waits)."""

from __future__ import annotations

import hashlib
import multiprocessing as mp
import os
import queue
import signal
import socket
import threading
import time

import numpy as np
import pytest
import zenoh

from fedcdl.proto import keys
from fedcdl.proto.inbox import Inbox
from fedcdl.proto.wire import FrameEncoder, Message, encode, expected_shapes_of
from fedcdl.proto.zenoh_bus import (ZenohBus, ZenohConfig, free_tcp_port, loopback, run_router, session_config,
                                   shm_pool_bytes)
from fedcdl.runtime.settings import BusConfig, ConfigError
from wire_support import SECRET, resnet8_tensors

RUN = "ztest"
CTX = mp.get_context("spawn")
pytestmark = pytest.mark.timeout(40)


def _digest(tensors: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(tensors):
        h.update(name.encode())
        h.update(np.ascontiguousarray(tensors[name]).tobytes())
    return h.hexdigest()


def _silo(config: ZenohConfig, me: int, others: list[int], results, done) -> None:
    """Child: subscribe, then token, wait for peers' tokens, publish round 0, gather, report."""
    bus = ZenohBus(config)
    try:
        mine = resnet8_tensors(seed=me)
        box = Inbox(SECRET, RUN, "weights", expected_shapes=expected_shapes_of(mine))
        for other in others:
            bus.subscribe(keys.weights(RUN, keys.silo_name(other)), box.on_message)
        bus.declare_alive(keys.alive(RUN, "silo", keys.silo_name(me)))
        missing = bus.wait_for_alive([keys.alive(RUN, "silo", keys.silo_name(o)) for o in others], 15)
        frame = encode(Message("weights", RUN, 0, keys.silo_name(me), time.time_ns(), 100, mine), SECRET)
        bus.publish(keys.weights(RUN, keys.silo_name(me)), frame)
        got = box.wait(0, {keys.silo_name(o) for o in others}, deadline_s=15)
        results.put((me, sorted(missing), {s: _digest(m.tensors) for s, m in got.items()},
                     dict(box.rejected), len(frame)))
        # stay up until the parent has every peer's report (each peer has our frame by then)
        done.wait(30)
    finally:
        bus.close()


def _collect(results, n: int, procs, timeout_s: float = 30) -> dict:
    out = {}
    end = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < end:
        try:
            item = results.get(timeout=0.5)
        except queue.Empty:
            if any(p.exitcode not in (None, 0) for p in procs):
                break
            continue
        out[item[0]] = item
    return out


def _stop(procs) -> None:
    for p in procs:
        p.join(timeout=5)
    for p in procs:
        if p.is_alive():
            os.kill(p.pid, signal.SIGKILL)
            p.join(timeout=5)


def test_config_validation_and_keys():
    with pytest.raises(ValueError):
        ZenohConfig(mode="bridge")
    with pytest.raises(ValueError):
        ZenohConfig(mode="client")
    conf = ZenohConfig(listen=("tcp/127.0.0.1:1",), lease_ms=1500).to_zenoh()
    assert '"enabled":false' in conf.get_json("scouting/multicast").replace(" ", "")
    assert conf.get_json("transport/link/tx/lease") == "1500"
    assert 1024 < free_tcp_port() < 65536


def test_two_peers_exchange_resnet8_both_ways():
    ports = [free_tcp_port(), free_tcp_port()]
    results, done = CTX.Queue(), CTX.Event()
    procs = [CTX.Process(target=_silo, args=(ZenohConfig(listen=(loopback(ports[i]),),
                                                         connect=(loopback(ports[1 - i]),)),
                                             i, [1 - i], results, done)) for i in range(2)]
    try:
        for p in procs:
            p.start()
        out = _collect(results, 2, procs)
    finally:
        done.set()
        _stop(procs)
    assert set(out) == {0, 1}, out
    for me, missing, digests, rejected, frame_bytes in out.values():
        other = 1 - me
        assert missing == [] and rejected == {}
        assert digests == {keys.silo_name(other): _digest(resnet8_tensors(seed=other))}
        assert 1_258_000 < frame_bytes < 1_270_000


def test_three_clients_through_a_router_process():
    port = free_tcp_port()
    router = CTX.Process(target=run_router, args=([loopback(port)],))
    results, done = CTX.Queue(), CTX.Event()
    silos = [CTX.Process(target=_silo, args=(ZenohConfig(mode="client", connect=(loopback(port),)),
                                             i, [j for j in range(3) if j != i], results, done)) for i in range(3)]
    try:
        router.start()
        for p in silos:
            p.start()
        out = _collect(results, 3, silos)
    finally:
        done.set()
        _stop(silos)
        if router.is_alive():
            os.kill(router.pid, signal.SIGTERM)  # run_router closes its session on SIGTERM
        router.join(timeout=5)
        if router.is_alive():
            os.kill(router.pid, signal.SIGKILL)
    assert set(out) == {0, 1, 2}, out
    for me, missing, digests, rejected, _ in out.values():
        assert missing == [] and rejected == {}
        assert digests == {keys.silo_name(j): _digest(resnet8_tensors(seed=j)) for j in range(3) if j != me}
    assert router.exitcode == 0


def _token_holder(config: ZenohConfig, token: str, ready) -> None:
    bus = ZenohBus(config)
    try:
        bus.declare_alive(token)
        ready.set()
        threading.Event().wait(60)  # until killed
    finally:
        bus.close()


def test_killed_peer_token_vanishes_with_its_link_not_its_lease():
    """With a one-minute lease on both sides, a token that vanishes within the generous
    10 s wait went with the broken TCP link (what a killed process leaves), not the lease."""
    port = free_tcp_port()
    token = keys.alive(RUN, "silo", "silo-7")
    ready = CTX.Event()
    child = CTX.Process(target=_token_holder, args=(ZenohConfig(listen=(loopback(port),), lease_ms=60_000),
                                                    token, ready))
    child.start()
    bus = None
    try:
        assert ready.wait(15)
        bus = ZenohBus(ZenohConfig(connect=(loopback(port),), lease_ms=60_000))
        assert bus.wait_for_alive([token], 10) == set()
        assert bus.alive(keys.alive_all(RUN)) == {token}
        gone = threading.Event()
        # kept referenced until the end: a dropped subscriber is undeclared
        watcher = bus.session.liveliness().declare_subscriber(
            token, lambda sample: gone.set() if sample.kind == zenoh.SampleKind.DELETE else None)
        os.kill(child.pid, signal.SIGKILL)
        assert gone.wait(10), "the token outlived its killed holder's link"
        watcher.undeclare()
        # the bus's own view hears of it through its own subscriber: a moment later at most
        end = time.monotonic() + 10
        while token in bus.alive(keys.alive_all(RUN)) and time.monotonic() < end:
            threading.Event().wait(0.005)
        assert token not in bus.alive(keys.alive_all(RUN))
    finally:
        if bus is not None:
            bus.close()
        if child.is_alive():
            os.kill(child.pid, signal.SIGKILL)
        child.join(timeout=5)


def _rogue(config: ZenohConfig, done) -> None:
    bus = ZenohBus(config)
    try:
        honest = resnet8_tensors(seed=5)
        key = keys.weights(RUN, "silo-1")
        bus.wait_subscribers([key, keys.weights(RUN, "silo-2")], 10)

        def msg(tensors, sender="silo-1", round_=0):
            return Message("weights", RUN, round_, sender, 0, 1, tensors)

        bad_shape = dict(honest, **{"fc.weight": np.zeros((1, 10), np.float32)})
        nan = dict(honest, **{"fc.bias": np.array([np.nan], np.float32)})
        bus.publish(key, encode(msg(honest), b"not the run secret"))  # forged
        bus.publish(key, os.urandom(5000))  # garbage
        bus.publish(key, encode(msg(nan), SECRET))  # non-finite
        bus.publish(key, encode(msg(bad_shape), SECRET))  # wrong shape
        bus.publish(keys.weights(RUN, "silo-2"), encode(msg(honest), SECRET))  # claims silo-1 on silo-2's key
        bus.publish(key, encode(msg(honest, round_=9), SECRET))  # far future
        bus.publish(key, bytes(encode(msg(honest), SECRET))[:-1])  # truncated
        done.wait(15)
    finally:
        bus.close()


def test_rogue_publisher_is_rejected_and_counted():
    port = free_tcp_port()
    done = CTX.Event()
    bus = ZenohBus(ZenohConfig(listen=(loopback(port),)))
    rogue = None
    try:
        box = Inbox(SECRET, RUN, "weights", expected_shapes=expected_shapes_of(resnet8_tensors()))
        bus.subscribe(keys.weights_all(RUN), box.on_message)
        rogue = CTX.Process(target=_rogue, args=(ZenohConfig(connect=(loopback(port),)), done))
        rogue.start()
        end = time.monotonic() + 20
        while sum(box.rejected.values()) < 7 and time.monotonic() < end:
            time.sleep(0.05)
        assert dict(box.rejected) == {"bad_signature": 1, "malformed": 2, "non_finite": 1,
                                      "wrong_shape": 1, "wrong_sender": 1, "future_round": 1}
        assert box.accepted == 0 and box.messages(0) == {}
    finally:
        done.set()
        if rogue is not None:
            rogue.join(timeout=10)
            if rogue.is_alive():
                os.kill(rogue.pid, signal.SIGKILL)
        bus.close()


def _reusing_publisher(config: ZenohConfig, rounds: int, done) -> None:
    """Child: publish ``rounds`` different backbones back to back out of one reused buffer."""
    bus = ZenohBus(config)
    try:
        key = keys.weights(RUN, "silo-1")
        bus.wait_subscribers([key], 10)
        encoder = FrameEncoder(SECRET)
        for round_ in range(rounds):
            frame = encoder.encode(Message("weights", RUN, round_, "silo-1", 0, 1, resnet8_tensors(seed=round_)))
            # the bytearray itself, and a memoryview of it for the last round
            bus.publish(key, frame if round_ < rounds - 1 else memoryview(frame))
        done.wait(15)
    finally:
        bus.close()


def test_shared_memory_pool_is_sized_from_the_run_s_messages():
    """Four weight messages (with slack for the header), at least 4 MiB; ``[bus] shm_pool_mb``
    overrides; an unknown message size keeps the 64 MiB default. The size reaches Zenoh."""
    bus = BusConfig(base_port=7000)
    assert shm_pool_bytes(bus, 1_262_000) == 6 * 2**20         # DroNet: 4 x (1.26 MB + 64 KiB)
    assert shm_pool_bytes(bus, 10_000) == 4 * 2**20
    assert shm_pool_bytes(bus, 25 * 2**20) == 101 * 2**20
    assert shm_pool_bytes(bus) == 64 * 2**20
    assert shm_pool_bytes(BusConfig(shm_pool_mb=12.0), 1_262_000) == 12 * 2**20
    config = session_config(bus, "silo", 0, [1], message_bytes=1_262_000)
    assert config.shm_pool_bytes == 6 * 2**20
    assert config.to_zenoh().get_json("transport/shared_memory/transport_optimization/pool_size") == str(6 * 2**20)
    with pytest.raises(ConfigError):
        BusConfig(shm_pool_mb=-1.0).validate()


@pytest.mark.parametrize("pool_bytes", [64 * 2**20, 2 * 2**20], ids=["pool-64MiB", "pool-holds-one-frame"])
def test_publish_copies_so_a_reused_encoder_buffer_is_safe(pool_bytes):
    """Also with a shared-memory pool that holds one 1.26 MB frame at a time: the frames that find
    it full still arrive, intact (Zenoh sends them over the link)."""
    rounds = 4
    port = free_tcp_port()
    done = CTX.Event()
    bus = ZenohBus(ZenohConfig(listen=(loopback(port),)))
    child = None
    try:
        box = Inbox(SECRET, RUN, "weights", expected_shapes=expected_shapes_of(resnet8_tensors()),
                    window_rounds=rounds)
        bus.subscribe(keys.weights_all(RUN), box.on_message)
        child = CTX.Process(target=_reusing_publisher, args=(ZenohConfig(connect=(loopback(port),), shm_pool_bytes=pool_bytes),
                                                                   rounds, done))
        child.start()
        end = time.monotonic() + 20
        while box.accepted + sum(box.rejected.values()) < rounds and time.monotonic() < end:
            time.sleep(0.05)
        assert dict(box.rejected) == {} and box.accepted == rounds
        for round_ in range(rounds):
            got = box.messages(round_)["silo-1"]
            assert _digest(got.tensors) == _digest(resnet8_tensors(seed=round_)), round_
    finally:
        done.set()
        if child is not None:
            child.join(timeout=10)
            if child.is_alive():
                os.kill(child.pid, signal.SIGKILL)
        bus.close()


def test_run_router_serves_clients_until_its_stop_event():
    """Two client sessions (which cannot open without a router) exchange a message through it;
    after the stop event the thread has returned without an error and freed its port."""
    port = free_tcp_port()
    stop, errors = threading.Event(), []

    def serve() -> None:
        try:
            run_router([loopback(port)], stop)
        except BaseException as exc:  # noqa: BLE001 - reported by the assertions below
            errors.append(exc)

    thread = threading.Thread(target=serve)
    thread.start()
    buses = []
    try:
        for _ in range(2):
            buses.append(ZenohBus(ZenohConfig(mode="client", connect=(loopback(port),))))
        got: queue.Queue = queue.Queue()
        key = keys.weights(RUN, "silo-0")
        buses[1].subscribe(key, lambda _key, payload: got.put(payload))
        assert buses[0].wait_subscribers([key], 10)
        buses[0].publish(key, b"through the router")
        assert got.get(timeout=10) == b"through the router"
        assert thread.is_alive() and errors == []
    finally:
        for bus in buses:
            bus.close()
        stop.set()
        thread.join(timeout=10)
    assert not thread.is_alive() and errors == []
    with socket.socket() as sock:  # the router's listener is closed
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", port))


def test_weights_publishers_block_and_a_slow_subscriber_back_pressures_instead_of_buffering():
    """Publishers are declared BLOCK + RELIABLE; with a stuck subscriber callback and a queue
    of 2, the sender stops before it has sent everything (nothing grows without bound), and
    once the callback is released every frame arrives, in order, none dropped. (Shared
    memory off: the bound is then the link's buffers; with it on, the 64 MB pool.)"""
    port = free_tcp_port()
    sender = ZenohBus(ZenohConfig(listen=(loopback(port),), shared_memory=False))
    receiver = ZenohBus(ZenohConfig(connect=(loopback(port),), rx_queue=2, shared_memory=False))
    key = keys.weights(RUN, "silo-1")
    release, sent_all = threading.Event(), threading.Event()
    received: list[int] = []
    # 64 MB in all: far more than the socket, transport and queue buffers hold (16 frames were
    # seen in flight once on a loaded machine, so the bound is half of 64, not of 32)
    n, size = 64, 1 << 20
    sent = [0]

    def slow(_key: str, payload: bytes) -> None:
        release.wait(30)
        received.append(int.from_bytes(payload[:4], "little"))

    def flood() -> None:
        for i in range(n):
            sender.publish(key, i.to_bytes(4, "little") + bytes(size))
            sent[0] += 1
        sent_all.set()

    try:
        sender.declare_publisher(key)
        pub = sender._publishers[key]
        assert pub.congestion_control == zenoh.CongestionControl.BLOCK
        assert pub.reliability == zenoh.Reliability.RELIABLE
        receiver.subscribe(key, slow)
        assert sender.wait_subscribers([key], 10)
        flooder = threading.Thread(target=flood, daemon=True)
        flooder.start()
        # Slowness only makes this hold more surely; an unbounded queue (or DROP) lets the
        # sender finish at memory speed.
        assert not sent_all.wait(2), "the sender was never held back by the stuck subscriber"
        assert sent[0] < n // 2, sent[0]
        release.set()
        assert sent_all.wait(30)
        end = time.monotonic() + 30
        while len(received) < n and time.monotonic() < end:
            threading.Event().wait(0.02)
        assert received == list(range(n))
    finally:
        release.set()
        receiver.close()
        sender.close()


def test_run_ports_lie_below_the_ephemeral_range():
    """Between the launcher's check and a silo's bind, an outgoing connection may take any
    ephemeral port: run ports are picked below the kernel's floor."""
    from fedcdl.proto.zenoh_bus import ephemeral_port_floor, free_port_range

    floor = ephemeral_port_floor()
    with open("/proc/sys/net/ipv4/ip_local_port_range") as ports:
        assert floor == int(ports.read().split()[0])
    for _ in range(20):
        assert free_tcp_port() < floor
        base = free_port_range(12)
        assert 20000 <= base and base + 12 <= floor


def test_fedcdl_ports_bounds_where_run_ports_are_drawn(monkeypatch):
    """FEDCDL_PORTS=LO-HI (a firewall's opening; each xdist worker's slice): every run port in it."""
    from fedcdl.proto.zenoh_bus import free_port_range, port_window

    monkeypatch.setenv("FEDCDL_PORTS", "23000-23019")
    for _ in range(20):
        base = free_port_range(4)
        assert 23000 <= base and base + 4 <= 23020
    assert port_window({"FEDCDL_PORTS": " 21000-21009 "}) == (21000, 21010)
    assert port_window({}) is None
    for bad, reason in (("21000", "expected LO-HI"), ("x-y", "expected LO-HI"), ("900-1000", "1024 <= LO"),
                        ("22000-21000", "LO <= HI")):
        with pytest.raises(ValueError, match=reason):
            port_window({"FEDCDL_PORTS": bad})
    monkeypatch.setenv("FEDCDL_PORTS", "23000-23002")
    with pytest.raises(ValueError, match="3 ports, a run here needs 12"):
        free_port_range(12)
    assert free_port_range(3) == 23000  # a window exactly as wide as the run


def _wait_until(check, timeout_s: float = 10.0) -> bool:
    end = time.monotonic() + timeout_s
    while not check() and time.monotonic() < end:
        threading.Event().wait(0.01)
    return check()


@pytest.mark.parametrize("bus_kind", ["memory", "zenoh"])
def test_a_token_declared_again_is_counted_even_if_its_absence_was_never_seen(bus_kind):
    """A server restarted within one look at ``alive`` (a forked or supervised restart) is still
    told apart from one that never left: its token's declarations are counted. (The SFL silo
    republishes its last update on that count moving; a kill -9 and a warm restart of the
    server within 0.7 s stalled a run before.)"""
    from fedcdl.proto.memory_bus import MemoryHub

    token = keys.alive(RUN, "coordinator", "0")
    opened = []
    if bus_kind == "memory":
        hub = MemoryHub()
        watcher, new_holder = hub.endpoint(), hub.endpoint
    else:
        port = free_tcp_port()
        watcher = ZenohBus(ZenohConfig(listen=(loopback(port),), shared_memory=False))

        def new_holder():
            return ZenohBus(ZenohConfig(connect=(loopback(port),), shared_memory=False))
    opened.append(watcher)
    try:
        assert watcher.token_arrivals(token) == 0
        first = new_holder()
        opened.append(first)
        first.declare_alive(token)
        assert _wait_until(lambda: watcher.token_arrivals(token) == 1), watcher.token_arrivals(token)
        first.close()
        second = new_holder()
        opened.append(second)
        second.declare_alive(token)
        assert _wait_until(lambda: watcher.token_arrivals(token) == 2), watcher.token_arrivals(token)
        assert token in watcher.alive(keys.alive_all(RUN))
    finally:
        for bus in reversed(opened):
            bus.close()


def test_liveness_rereads_the_token_view_only_when_the_bus_says_it_moved(monkeypatch):
    """A wait polls ``Liveness`` every 50 ms; over Zenoh the token view is read again only when
    ``alive_version`` moved (a token declared or gone), and such a change is seen at the next look."""
    from fedcdl.proto import liveness as liveness_module
    from fedcdl.proto.liveness import Liveness, token_key

    secret = b"s" * 32
    reads = []
    real_view = liveness_module.silo_token_view

    def counted(*args, **kwargs):
        reads.append(1)
        return real_view(*args, **kwargs)

    monkeypatch.setattr(liveness_module, "silo_token_view", counted)
    port = free_tcp_port()
    watcher = ZenohBus(ZenohConfig(listen=(loopback(port),), shared_memory=False))
    opened = [watcher]
    try:
        first = ZenohBus(ZenohConfig(connect=(loopback(port),), shared_memory=False))
        opened.append(first)
        first.declare_alive(token_key(secret, RUN, "silo", "1"))
        assert watcher.wait_for_alive([token_key(secret, RUN, "silo", "1")], 10.0) == set()
        live = Liveness(watcher, RUN, 3, secret=secret)
        assert "silo-1" in live() and "silo-1" in live.seen  # its first look starts the watch
        settled = [watcher.alive_version()]  # whose history may still be arriving: let it land
        for _ in range(50):
            time.sleep(0.1)
            settled.append(watcher.alive_version())
            if len(settled) >= 3 and settled[-1] == settled[-2] == settled[-3]:
                break
        live()
        version, before = watcher.alive_version(), len(reads)
        for _ in range(5):
            assert "silo-1" in live()
        assert len(reads) == before and watcher.alive_version() == version  # nothing moved: no re-read
        second = ZenohBus(ZenohConfig(connect=(loopback(port),), shared_memory=False))
        opened.append(second)
        second.declare_alive(token_key(secret, RUN, "silo", "2"))
        assert _wait_until(lambda: watcher.alive_version() != version)
        assert _wait_until(lambda: "silo-2" in live() and "silo-2" in live.seen)  # seen, not merely unknown
        assert len(reads) > before
        opened.remove(first)
        first.close()
        assert _wait_until(lambda: "silo-1" not in live()) and "silo-1" in live.gone
    finally:
        for bus in reversed(opened):
            bus.close()
