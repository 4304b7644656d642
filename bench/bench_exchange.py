"""Weights exchange vs raw Zenoh, between two processes, measured in one run.

    python bench/bench_exchange.py [--iterations 200] [--macs hmac-sha256,blake3]
                                   [--models resnet8,25mb] [--encoder frame|bytes] [--no-shm]
                                   [--allocator kept|system]

Ping-pong round trips over loopback between this process and a spawned echo process:

- raw:     Publisher.put(bytes) -> subscriber receive (payload.to_bytes()) -> put back
           the received bytes -> receive; a pre-built frame of the same size.
- project: encode (``--encoder frame``: wire.FrameEncoder, one reused buffer, the default;
           ``bytes``: wire.encode, a new frame each time) -> ZenohBus.publish -> dispatcher
           -> wire.decode (verify + views + finiteness) -> re-encode the decoded tensors ->
           publish back -> receive -> decode. Two encodes and two decodes per round trip.

Raw and every MAC's project round trip are interleaved iteration by iteration, so all see
the same machine state. Prints median and p95 of each, the ratio to raw, the primitive
costs that bound the ratio (one MAC pass, one memcpy, one finiteness pass, a buffer of
fresh pages) timed in the same iterations, and the targets at 1.26 MB (issue 18): keyed
BLAKE3 <= 1.5 x raw, HMAC-SHA256 <= 2.5 x raw. Both processes set their C allocator as a fedcdl
silo does (``--allocator kept``, runtime.allocator) unless ``--allocator system`` is given.
"""

from __future__ import annotations

import argparse
import hmac
import mmap
import multiprocessing as mp
import os
import queue
import signal
import statistics
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import zenoh  # noqa: E402

from fedcdl.proto import wire  # noqa: E402
from fedcdl.proto.wire import MACS, Message, decode, encode  # noqa: E402
from fedcdl.proto.zenoh_bus import ZenohBus, ZenohConfig, free_tcp_port, loopback  # noqa: E402
from fedcdl.runtime.allocator import ALLOCATORS, use_allocator  # noqa: E402

SECRET = b"bench-secret-0123456789"
RUN = "bench"
PING_RAW, PONG_RAW = "bench/raw/ping", "bench/raw/pong"
PING, PONG = "bench/proj/ping", "bench/proj/pong"
TARGETS = {"blake3": 1.5, "hmac-sha256": 2.5}  # at 1.26 MB (resnet8), issue 18


def resnet8_backbone() -> dict[str, np.ndarray]:
    """The DroNet ResNet-8 tensor table: 314,657 float32 parameters + 704 BN buffer floats + 6 int64."""
    shapes: dict[str, tuple[int, ...]] = {"conv1.weight": (32, 1, 5, 5), "conv1.bias": (32,)}
    bns = []
    for stage, (cin, cout) in enumerate([(32, 32), (32, 64), (64, 128)], start=1):
        p = f"stage{stage}"
        shapes.update({f"{p}.conv1.weight": (cout, cin, 3, 3), f"{p}.conv1.bias": (cout,),
                       f"{p}.conv2.weight": (cout, cout, 3, 3), f"{p}.conv2.bias": (cout,),
                       f"{p}.shortcut.weight": (cout, cin, 1, 1), f"{p}.shortcut.bias": (cout,)})
        bns += [(f"{p}.bn1", cin), (f"{p}.bn2", cout)]
    for name, ch in bns:
        shapes.update({f"{name}.weight": (ch,), f"{name}.bias": (ch,)})
    shapes.update({"fc.weight": (1, 6272), "fc.bias": (1,)})
    rng = np.random.default_rng(0)
    tensors = {n: rng.standard_normal(s).astype(np.float32) for n, s in shapes.items()}
    assert sum(a.size for a in tensors.values()) == 314_657
    for name, ch in bns:
        tensors[f"{name}.running_mean"] = np.zeros(ch, np.float32)
        tensors[f"{name}.running_var"] = np.ones(ch, np.float32)
        tensors[f"{name}.num_batches_tracked"] = np.array(0, np.int64)
    return tensors


def big_model(total_bytes: int = 25_000_000) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(1)
    per = 250_000
    return {f"layer{i}.weight": rng.standard_normal(per).astype(np.float32)
            for i in range(total_bytes // (4 * per))}


MODELS = {"resnet8": resnet8_backbone, "25mb": big_model}


class Encoders:
    """The project's encode step: one wire.FrameEncoder per MAC (reused buffer) or wire.encode."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._frame = {mac: wire.FrameEncoder(SECRET, mac) for mac in MACS} if kind == "frame" else {}

    def __call__(self, msg: Message, mac: str):
        return self._frame[mac].encode(msg) if self._frame else encode(msg, SECRET, mac=mac)


def _config(listen: int | None, connect: int | None, shm: bool) -> ZenohConfig:
    return ZenohConfig(listen=(loopback(listen),) if listen else (),
                       connect=(loopback(connect),) if connect else (), shared_memory=shm,
                       shm_pool_bytes=128 * 2**20, rx_queue=4)


def echo(port: int, shm: bool, encoder: str, ready, allocator: str = "kept") -> None:
    """Child: bounce raw bytes as they are, and project frames through decode + encode."""
    use_allocator(allocator)
    bus = ZenohBus(_config(port, None, shm))
    try:
        session = bus.session
        raw_pub = session.declare_publisher(PONG_RAW, congestion_control=zenoh.CongestionControl.BLOCK,
                                            reliability=zenoh.Reliability.RELIABLE)
        raw_sub = session.declare_subscriber(PING_RAW, zenoh.handlers.FifoChannel(4))
        bus.declare_publisher(PONG)
        encoders = Encoders(encoder)

        def on_ping(key: str, payload: bytes) -> None:
            msg = decode(payload, SECRET, expected_run=RUN)
            reply = Message("weights", RUN, msg.round, "echo", time.time_ns(), msg.samples, msg.tensors)
            bus.publish(PONG, encoders(reply, MACS[payload[5]]))  # answer with the sender's MAC

        bus.subscribe(PING, on_ping)

        def raw_loop() -> None:
            while True:
                try:
                    sample = raw_sub.handler.recv()
                except Exception:
                    return
                raw_pub.put(sample.payload.to_bytes())

        threading.Thread(target=raw_loop, daemon=True).start()
        bus.declare_alive("bench/alive/echo")
        ready.set()
        signal.sigwait({signal.SIGTERM})
    finally:
        bus.close()


def _stats(samples_s: list[float]) -> tuple[float, float]:
    ordered = sorted(samples_s)
    return statistics.median(ordered) * 1e3, ordered[min(len(ordered) - 1, int(0.95 * len(ordered)))] * 1e3


_REPLIES: queue.Queue = queue.Queue()
_SUBSCRIBED: list[bool] = []


def bench_model(bus: ZenohBus, name: str, tensors: dict[str, np.ndarray], iterations: int,
                macs: list[str], encoders: Encoders) -> list[dict]:
    """Raw, one project round trip per MAC and the primitives, interleaved in every iteration."""
    session = bus.session
    raw_pub = session.declare_publisher(PING_RAW, congestion_control=zenoh.CongestionControl.BLOCK,
                                        reliability=zenoh.Reliability.RELIABLE)
    raw_sub = session.declare_subscriber(PONG_RAW, zenoh.handlers.FifoChannel(4))
    replies = _REPLIES
    if not _SUBSCRIBED:  # once per process: a second subscription would decode every reply twice
        bus.subscribe(PONG, lambda key, payload: _REPLIES.put(decode(payload, SECRET, expected_run=RUN)))
        _SUBSCRIBED.append(True)
    frame_bytes = encode(Message("weights", RUN, 0, "bench", 0, 1, tensors), SECRET)
    primitive = Primitives(frame_bytes, tensors, macs)
    if not (bus.wait_subscribers([PING], 10) and raw_pub.matching_status.matching):
        time.sleep(0.5)
    raw_rtt: list[float] = []
    proj_rtt: dict[str, list[float]] = {mac: [] for mac in macs}
    warmup = max(5, iterations // 10)
    count = 0
    try:
        for i in range(warmup + iterations):
            t0 = time.perf_counter()
            raw_pub.put(frame_bytes)
            got = raw_sub.handler.recv().payload.to_bytes()
            t1 = time.perf_counter()
            assert len(got) == len(frame_bytes)
            del got
            if i >= warmup:
                raw_rtt.append(t1 - t0)
            for mac in macs:
                t2 = time.perf_counter()
                bus.publish(PING, encoders(Message("weights", RUN, count, "bench", time.time_ns(), 1, tensors), mac))
                reply = replies.get(timeout=60)
                t3 = time.perf_counter()
                assert reply.round == count
                del reply
                count += 1
                if i >= warmup:
                    proj_rtt[mac].append(t3 - t2)
            primitive.sample(record=i >= warmup)
    finally:
        raw_sub.undeclare()
        raw_pub.undeclare()
    raw_med, raw_p95 = _stats(raw_rtt)
    costs = primitive.medians_ms()
    rows = []
    for mac in macs:
        proj_med, proj_p95 = _stats(proj_rtt[mac])
        rows.append({"mac": mac, "model": name, "bytes": len(frame_bytes), "raw_med_ms": raw_med,
                     "raw_p95_ms": raw_p95, "proj_med_ms": proj_med, "proj_p95_ms": proj_p95,
                     "ratio_med": proj_med / raw_med, "ratio_p95": proj_p95 / raw_p95, "primitives": costs})
    return rows


def _median_ms(fn, repeats: int) -> float:
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return statistics.median(samples) * 1e3


def local_costs(tensors: dict[str, np.ndarray], mac: str, encoders: Encoders, repeats: int) -> tuple[float, float]:
    """Median ms of one encode (the bench's encoder) and one decode of this message, in-process."""
    msg = Message("weights", RUN, 0, "bench", 0, 1, tensors)
    frame = encode(msg, SECRET, mac=mac)
    return _median_ms(lambda: encoders(msg, mac), repeats), _median_ms(lambda: decode(frame, SECRET), repeats)


def _fresh_pages(size: int) -> None:
    """Map ``size`` bytes of new anonymous memory and touch every page (what a new buffer costs
    when the allocator hands back pages the kernel has to fault in)."""
    block = mmap.mmap(-1, size)
    try:
        np.frombuffer(block, dtype=np.uint8)[::mmap.PAGESIZE] = 1
    finally:
        block.close()


class Primitives:
    """The operations a round trip is made of, over one frame, timed once per iteration."""

    def __init__(self, frame: bytes, tensors: dict[str, np.ndarray], macs: list[str]) -> None:
        self.frame = frame
        self.floats = np.concatenate([a.reshape(-1) for a in tensors.values() if a.dtype.kind == "f"])
        self.target = bytearray(len(frame))
        key = wire._blake3_key(SECRET) if "blake3" in macs else b""
        ops = {}
        for mac in macs:
            if mac == "hmac-sha256":
                ops["mac hmac-sha256"] = lambda: hmac.digest(SECRET, frame, "sha256")
            else:
                blake3 = wire._blake3()
                ops["mac blake3"] = lambda: blake3(frame, key=key).digest()
        ops["memcpy"] = lambda: self.target.__setitem__(slice(None), frame)
        ops["isfinite"] = lambda: np.isfinite(self.floats).all()
        ops["fresh pages"] = lambda: _fresh_pages(len(frame))
        self.ops = ops
        self.samples: dict[str, list[float]] = {name: [] for name in ops}

    def sample(self, record: bool) -> None:
        for name, op in self.ops.items():
            t0 = time.perf_counter()
            op()
            if record:
                self.samples[name].append(time.perf_counter() - t0)

    def medians_ms(self) -> dict[str, float]:
        return {name: statistics.median(xs) * 1e3 for name, xs in self.samples.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--models", default="resnet8,25mb")
    parser.add_argument("--no-shm", action="store_true", help="disable Zenoh shared memory")
    parser.add_argument("--macs", default="hmac-sha256,blake3", help="message MACs to measure (proto.wire.MACS)")
    parser.add_argument("--encoder", choices=("frame", "bytes"), default="frame",
                        help="frame: wire.FrameEncoder (reused buffer); bytes: wire.encode (new frame)")
    parser.add_argument("--allocator", choices=ALLOCATORS, default="kept",
                        help="kept: freed memory kept for reuse, as in a fedcdl silo; system: glibc's defaults")
    args = parser.parse_args()
    use_allocator(args.allocator)
    shm = not args.no_shm
    macs = args.macs.split(",")
    for mac in macs:
        if mac not in MACS:
            parser.error(f"--macs: unknown mac {mac!r}; expected some of {','.join(MACS)}")
    port = free_tcp_port()
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    child = ctx.Process(target=echo, args=(port, shm, args.encoder, ready, args.allocator))
    child.start()
    bus = None
    rows = []
    prims = {}
    encoders = Encoders(args.encoder)
    try:
        if not ready.wait(20):
            raise RuntimeError("echo process did not come up")
        bus = ZenohBus(_config(None, port, shm))
        if bus.wait_for_alive(["bench/alive/echo"], 10):
            raise RuntimeError("echo process not reachable")
        for name in args.models.split(","):
            tensors = MODELS[name]()
            iterations = args.iterations if name == "resnet8" else max(20, args.iterations // 4)
            model_rows = bench_model(bus, name, tensors, iterations, macs, encoders)
            repeats = 20 if name == "resnet8" else 5
            for row in model_rows:
                enc_ms, dec_ms = local_costs(tensors, row["mac"], encoders, repeats)
                row.update(iterations=iterations, encode_ms=enc_ms, decode_ms=dec_ms)
            prims[name] = model_rows[0]["primitives"]
            rows += model_rows
    finally:
        if bus is not None:
            bus.close()
        if child.is_alive():
            os.kill(child.pid, signal.SIGTERM)
        child.join(timeout=10)
        if child.is_alive():
            os.kill(child.pid, signal.SIGKILL)
    import datetime
    import platform

    print(f"ping-pong round trips between two processes over loopback, shared memory {'on' if shm else 'off'}, "
          f"encoder {args.encoder}, allocator {args.allocator}, {os.cpu_count()} CPUs, {platform.node()}, "
          f"{datetime.datetime.now().astimezone().isoformat(timespec='seconds')}, "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"{'mac':12} {'model':8} {'frame MB':>9} {'iters':>5} {'raw med':>8} {'raw p95':>8} {'proj med':>9} "
          f"{'proj p95':>9} {'ratio med':>9} {'ratio p95':>9} {'encode':>7} {'decode':>7}  (ms)")
    for r in rows:
        print(f"{r['mac']:12} {r['model']:8} {r['bytes'] / 1e6:9.3f} {r['iterations']:5d} {r['raw_med_ms']:8.2f} "
              f"{r['raw_p95_ms']:8.2f} {r['proj_med_ms']:9.2f} {r['proj_p95_ms']:9.2f} "
              f"{r['ratio_med']:9.2f} {r['ratio_p95']:9.2f} {r['encode_ms']:7.2f} {r['decode_ms']:7.2f}")
    print("primitives over one frame, median ms, timed in the same iterations:")
    for name, costs in prims.items():
        print(f"  {name:8} " + "  ".join(f"{k} {v:.3f}" for k, v in costs.items()))
    print("floor = raw + 4 MAC passes + 2 memcpy + 2 finiteness passes (two encodes, two decodes):")
    for r in rows:
        costs = prims[r["model"]]
        floor = r["raw_med_ms"] + 4 * costs[f"mac {r['mac']}"] + 2 * costs["memcpy"] + 2 * costs["isfinite"]
        verdict = ""
        if r["model"] == "resnet8" and r["mac"] in TARGETS:
            target = TARGETS[r["mac"]]
            verdict = f"  target <= {target}: {'met' if r['ratio_med'] <= target else 'MISSED'}" \
                f" (floor {'allows it' if floor / r['raw_med_ms'] <= target else 'rules it out'})"
        print(f"  {r['mac']:12} {r['model']:8} floor {floor:8.2f} ms = {floor / r['raw_med_ms']:5.2f} x raw, "
              f"measured {r['ratio_med']:5.2f} x{verdict}")
    print(f"rerun: python bench/bench_exchange.py --iterations {args.iterations} --macs {args.macs} "
          f"--models {args.models} --encoder {args.encoder}{' --no-shm' if not shm else ''}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
