"""The Bus contract, one set of cases run over both twins: MemoryBus in this process, and
ZenohBus with two real Zenoh sessions (peers on loopback) in a spawned child process.

Each case is a function of two connected endpoints (a, b) that asserts the contract; the
Zenoh side runs the very same function in a fresh interpreter (sessions are never opened
in the pytest process) and reports the assertion it failed, if any.
"""

from __future__ import annotations

import multiprocessing as mp
import threading
import time
import traceback

import pytest

from fedcdl.proto.bus import Bus

RUN = "contract"
CTX = mp.get_context("spawn")
WAIT_S = 10.0  # generous bound for a loaded machine; every wait below ends as soon as it can


def _token(name: str) -> str:
    return f"fedcdl/{RUN}/alive/silo/{name}"


def _subscriber(bus: Bus, key_expr: str) -> tuple[list[tuple[str, bytes]], threading.Condition]:
    got: list[tuple[str, bytes]] = []
    cond = threading.Condition()

    def on_message(key: str, payload: bytes) -> None:
        with cond:
            got.append((key, payload))
            cond.notify_all()

    bus.subscribe(key_expr, on_message)
    return got, cond


def _wait_count(got: list, cond: threading.Condition, n: int) -> None:
    end = time.monotonic() + WAIT_S
    with cond:
        while len(got) < n and time.monotonic() < end:
            cond.wait(0.05)


def _ready(a: Bus, b: Bus) -> None:
    """The readiness protocol: b subscribed before declaring its token; a waits for the token."""
    b.declare_alive(_token("b"))
    assert a.wait_for_alive([_token("b")], WAIT_S) == set()


def case_delivery_in_order_with_wildcards(a: Bus, b: Bus) -> None:
    got, cond = _subscriber(b, f"fedcdl/{RUN}/weights/*")
    _ready(a, b)
    frames = [bytes([i]) * (1000 + i) for i in range(20)]
    for frame in frames:
        a.publish(f"fedcdl/{RUN}/weights/silo-0", frame)
    a.publish(f"fedcdl/{RUN}/metrics/silo-0", b"not matched")
    _wait_count(got, cond, len(frames))
    time.sleep(0.2)  # a non-matching frame, had it been delivered, would be here by now
    assert [payload for _, payload in got] == frames
    assert {key for key, _ in got} == {f"fedcdl/{RUN}/weights/silo-0"}


def case_byte_counters(a: Bus, b: Bus) -> None:
    got, cond = _subscriber(b, f"fedcdl/{RUN}/global")
    _ready(a, b)
    tx0, rx0 = a.bytes_tx, b.bytes_rx
    for size in (10, 1000, 100_000):
        a.publish(f"fedcdl/{RUN}/global", b"x" * size)
    _wait_count(got, cond, 3)
    assert a.bytes_tx - tx0 == 101_010
    assert b.bytes_rx - rx0 == 101_010


def case_liveliness(a: Bus, b: Bus) -> None:
    assert a.wait_for_alive([_token("nobody")], 0.3) == {_token("nobody")}
    b.declare_alive(_token("b"))
    assert a.wait_for_alive([_token("b")], WAIT_S) == set()
    assert _token("b") in a.alive(f"fedcdl/{RUN}/alive/**")
    a.refresh_alive(f"fedcdl/{RUN}/alive/**", timeout_s=WAIT_S)  # ends when every reply is in
    assert _token("b") in a.alive(f"fedcdl/{RUN}/alive/**")
    b.close()
    end = time.monotonic() + WAIT_S
    while _token("b") in a.alive(f"fedcdl/{RUN}/alive/**") and time.monotonic() < end:
        time.sleep(0.02)
    assert _token("b") not in a.alive(f"fedcdl/{RUN}/alive/**")


def case_bounded_waits_and_closed_bus(a: Bus, b: Bus) -> None:
    for bad in (float("inf"), float("nan"), -1.0):
        with pytest.raises(ValueError, match="finite"):
            a.wait_for_alive([_token("b")], bad)
    b.close()
    b.close()  # idempotent
    with pytest.raises(RuntimeError):
        b.publish(f"fedcdl/{RUN}/global", b"late")


CASES = {name: fn for name, fn in globals().items() if name.startswith("case_")}


def _memory_pair() -> tuple[Bus, Bus]:
    from fedcdl.proto.memory_bus import MemoryHub

    hub = MemoryHub()
    return hub.endpoint(), hub.endpoint()


def _zenoh_case(name: str, port_a: int, port_b: int, results) -> None:
    """Child process: two peer sessions, b connected to a, then the case."""
    from fedcdl.proto.zenoh_bus import ZenohBus, ZenohConfig, loopback

    a = ZenohBus(ZenohConfig(listen=(loopback(port_a),)))
    b = None
    try:
        b = ZenohBus(ZenohConfig(listen=(loopback(port_b),), connect=(loopback(port_a),)))
        CASES[name](a, b)
        results.put((name, None))
    except BaseException:  # noqa: BLE001 - report any failure to the parent
        results.put((name, traceback.format_exc()))
    finally:
        if b is not None:
            b.close()
        a.close()


@pytest.mark.parametrize("name", sorted(CASES))
def test_memory_bus_keeps_the_contract(name):
    a, b = _memory_pair()
    try:
        CASES[name](a, b)
    finally:
        a.close()
        b.close()


@pytest.mark.process
@pytest.mark.timeout(60)
@pytest.mark.parametrize("name", sorted(CASES))
def test_zenoh_bus_keeps_the_contract(name):
    from fedcdl.proto.zenoh_bus import free_port_range

    base = free_port_range(2)
    results = CTX.Queue()
    proc = CTX.Process(target=_zenoh_case, args=(name, base, base + 1, results))
    proc.start()
    try:
        got_name, failure = results.get(timeout=45)
    finally:
        proc.join(timeout=15)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=5)
    assert got_name == name
    assert failure is None, failure
    assert proc.exitcode == 0
