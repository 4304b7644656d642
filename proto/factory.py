"""One place that builds a process's bus from the run's ``[bus]`` settings.

The roles and the launchers name a bus kind, never a bus class: ``memory`` (:class:`MemoryBus`
endpoints of one :class:`MemoryHub`, every role in one process) or ``zenoh`` (one Zenoh
session per process, settings from :func:`proto.zenoh_bus.session_config`). A new transport is
a :class:`proto.bus.Bus` subclass and one entry of :data:`BUSES`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fedcdl.proto.bus import Bus


def _memory(bus: Any, role: str, silo_id: int | None, sources: list[int] | None, hub: Any,
            message_bytes: int) -> Bus:
    if hub is None:
        raise ValueError("[bus] kind memory: its endpoints share one hub, in the process that runs every role")
    return hub.endpoint()


def _zenoh(bus: Any, role: str, silo_id: int | None, sources: list[int] | None, hub: Any,
           message_bytes: int) -> Bus:
    from fedcdl.proto.zenoh_bus import ZenohBus, session_config

    return ZenohBus(session_config(bus, role, silo_id, sources, message_bytes))


BUSES: dict[str, Callable[..., Bus]] = {"memory": _memory, "zenoh": _zenoh}


def open_bus(bus: Any, role: str, silo_id: int | None = None, sources: list[int] | None = None,
             hub: Any = None, message_bytes: int = 0) -> Bus:
    """The bus of one role of a run: ``bus`` its ``[bus]`` settings, ``role`` "silo" or
    "coordinator", ``sources`` the silos it receives from directly, ``hub`` the memory hub,
    ``message_bytes`` the size of the run's weight messages (0: unknown)."""
    if bus.kind not in BUSES:
        raise ValueError(f"[bus] kind: {bus.kind!r} is not one of {sorted(BUSES)}")
    return BUSES[bus.kind](bus, role, silo_id, sources, hub, message_bytes)


def new_hub() -> Any:
    """The shared medium of a memory run's endpoints."""
    from fedcdl.proto.memory_bus import MemoryHub

    return MemoryHub()


def preload(kind: str) -> None:
    """Import what a bus of this kind needs (a fork server does, once, before it forks)."""
    if kind == "zenoh":
        import fedcdl.proto.zenoh_bus  # noqa: F401


def prepare_process(kind: str) -> None:
    """What a process of this bus kind does once before opening a bus: Zenoh's own warnings
    into its stderr (and the binding imported, which a fork server does before forking)."""
    if kind == "zenoh":
        from fedcdl.proto.zenoh_bus import log_zenoh_warnings

        log_zenoh_warnings()
