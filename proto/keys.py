"""Key expressions of the bus: the only place the `fedcdl/<run>/...` layout is spelled out."""

from __future__ import annotations

import re

PREFIX = "fedcdl"
_ID = re.compile(r"^[A-Za-z0-9_.-]{1,80}$")  # a run: its id (<= 64) and its key nonce


def _check(part: str, what: str) -> str:
    if not _ID.match(part):
        raise ValueError(f"invalid {what} {part!r}: use 1-80 characters of [A-Za-z0-9_.-]")
    return part


def silo_name(silo_id: int) -> str:
    """Sender name of silo ``silo_id`` in headers and keys."""
    return f"silo-{int(silo_id)}"


def silo_id_of(sender: str) -> int:
    """Inverse of :func:`silo_name`; raises ValueError for anything else."""
    if not sender.startswith("silo-") or not sender[5:].isdigit():
        raise ValueError(f"not a silo sender name: {sender!r}")
    return int(sender[5:])


COORDINATOR = "coordinator"


def weights(run: str, sender: str) -> str:
    return f"{PREFIX}/{_check(run, 'run id')}/weights/{_check(sender, 'sender')}"


def weights_all(run: str) -> str:
    return f"{PREFIX}/{_check(run, 'run id')}/weights/*"


def global_model(run: str) -> str:
    return f"{PREFIX}/{_check(run, 'run id')}/global"


def metrics(run: str, sender: str) -> str:
    return f"{PREFIX}/{_check(run, 'run id')}/metrics/{_check(sender, 'sender')}"


def metrics_all(run: str) -> str:
    return f"{PREFIX}/{_check(run, 'run id')}/metrics/*"


def ctl(run: str, topic: str) -> str:
    return f"{PREFIX}/{_check(run, 'run id')}/ctl/{_check(topic, 'control topic')}"


def ctl_all(run: str) -> str:
    return f"{PREFIX}/{_check(run, 'run id')}/ctl/*"


def alive(run: str, role: str, ident: str, tag: str = "") -> str:
    """A process's liveliness token; ``tag``: its signature (proto.liveness.token_key)."""
    key = f"{PREFIX}/{_check(run, 'run id')}/alive/{_check(role, 'role')}/{_check(ident, 'id')}"
    return f"{key}/{_check(tag, 'token tag')}" if tag else key


def alive_all(run: str) -> str:
    return f"{PREFIX}/{_check(run, 'run id')}/alive/**"


def last_part(key: str) -> str:
    return key.rsplit("/", 1)[-1]


def key_matches(pattern: str, key: str) -> bool:
    """Match a key against a pattern using Zenoh's `*` (one chunk) and `**` (any chunks)."""
    return _match(pattern.split("/"), key.split("/"))


def _match(pat: list[str], key: list[str]) -> bool:
    if not pat:
        return not key
    head, rest = pat[0], pat[1:]
    if head == "**":
        return any(_match(rest, key[i:]) for i in range(len(key) + 1))
    if not key:
        return False
    return (head == "*" or head == key[0]) and _match(rest, key[1:])
