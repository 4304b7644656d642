"""Free TCP ports for a run's endpoints: picked below the kernel's ephemeral range, inside the
``FEDCDL_PORTS`` window when one is set. Plain sockets; no transport is imported."""

from __future__ import annotations

import os
import socket
import time


def _ports_free(host: str, ports: range) -> bool:
    sockets = []
    try:
        for port in ports:
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sockets.append(sock)
            sock.bind((host, port))
        return True
    except OSError:
        return False
    finally:
        for sock in sockets:
            sock.close()


def ephemeral_port_floor(default: int = 32768) -> int:
    """The lowest port the kernel hands out for outgoing connections (Linux; else the IANA default)."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as ports:
            return int(ports.read().split()[0])
    except (OSError, ValueError, IndexError):
        return default


PORTS_ENV = "FEDCDL_PORTS"
"""``LO-HI``: where fedcdl picks its run ports (a firewall's opening; the test suite gives each
worker its own slice so concurrent runs never draw the same ports)."""


def port_window(environ: dict[str, str] | None = None) -> tuple[int, int] | None:
    """The ``FEDCDL_PORTS`` window as (lo, hi exclusive), or None when unset."""
    text = (os.environ if environ is None else environ).get(PORTS_ENV, "").strip()
    if not text:
        return None
    try:
        lo, hi = (int(part) for part in text.split("-"))
    except ValueError:
        raise ValueError(f"{PORTS_ENV}={text!r}: expected LO-HI, e.g. 20000-25999") from None
    if not 1024 <= lo <= hi <= 65535:
        raise ValueError(f"{PORTS_ENV}={text!r}: expected 1024 <= LO <= HI <= 65535")
    return lo, hi + 1


def free_port_range(count: int, host: str = "127.0.0.1", start: int = 20000, stop: int | None = None) -> int:
    """A base port such that base .. base+count-1 are all free on ``host`` right now.

    The range stays below the ephemeral ports: between our check and a silo's bind, any
    outgoing connection on the machine (a silo dialling its neighbours) could take a port
    from that range, and the silo would fail with "address in use". ``FEDCDL_PORTS=LO-HI``
    replaces the default window."""
    import random

    window = port_window() if stop is None else None
    if window is not None:
        start, stop = window
        if stop - start < count:
            raise ValueError(f"{PORTS_ENV}: {stop - start} ports, a run here needs {count}")
    floor = ephemeral_port_floor()
    stop = stop if stop is not None else (floor if floor - start >= 4 * count else 60000)
    rng = random.Random(os.getpid() ^ time.time_ns())
    for _ in range(200):
        base = rng.randrange(start, stop - count + 1)
        if _ports_free(host, range(base, base + count)):
            return base
    raise RuntimeError(f"no {count} consecutive free ports on {host}")


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that was free a moment ago, below the ephemeral range."""
    return free_port_range(1, host)


def loopback(port: int) -> str:
    return f"tcp/127.0.0.1:{int(port)}"
