"""The run's control stream: the coordinator's roster and the silos' status, as signed
``ctl`` messages on ``fedcdl/<run>/ctl/...``.

- roster (coordinator, key ``ctl/roster``): which silos are out of the run after the join
  deadline (``absent``), and ``abort`` when too few joined for the run to go on. Sent when
  start-up ends and again every round, so a silo that comes up late learns it was left out.
- status (a silo, key ``ctl/status.<sender>``): ``diverged`` when its weights stopped being
  finite; it leaves the run, and nobody waits for it again.
- closed (coordinator, key ``ctl/closed``): the coordinator has closed the run's last round
  (it holds every silo's last messages); a silo keeps its session open until then, since
  closing it sooner can drop its last messages in flight.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from fedcdl.proto import keys
from fedcdl.proto.channel import Channel
from fedcdl.proto.inbox import Inbox
from fedcdl.proto.wire import Message

ROSTER = "roster"
STATUS = "status"
CLOSED = "closed"
STATES = ("diverged",)


@dataclass(frozen=True)
class Roster:
    absent: frozenset[str] = field(default_factory=frozenset)
    abort: bool = False
    reason: str = ""


def roster_key(run: str) -> str:
    return keys.ctl(run, ROSTER)


def status_key(run: str, sender: str) -> str:
    return keys.ctl(run, f"{STATUS}.{sender}")


def send_roster(channel: Channel, roster: Roster) -> None:
    channel.send(roster_key(channel.run_id), "ctl", 0, {},
                 meta={"topic": ROSTER, "absent": sorted(roster.absent), "abort": roster.abort,
                       "reason": roster.reason})


def closed_key(run: str) -> str:
    return keys.ctl(run, CLOSED)


def send_closed(channel: Channel, last_round: int) -> None:
    channel.send(closed_key(channel.run_id), "ctl", last_round, {}, meta={"topic": CLOSED})


def send_status(channel: Channel, state: str, round_k: int) -> None:
    if state not in STATES:
        raise ValueError(f"unknown silo state {state!r}; one of {STATES}")
    channel.send(status_key(channel.run_id, channel.sender), "ctl", round_k, {}, meta={"topic": STATUS, "state": state})


def listen(channel: Channel, rounds: int, on_roster: Callable[[Roster], None],
           on_status: Callable[[str, str, int], None],
           on_closed: Callable[[int], None] | None = None) -> Inbox:
    """Subscribe to the run's control stream; calls ``on_roster(roster)`` for the coordinator's
    rosters, ``on_status(sender, state, round)`` for silos' status messages and
    ``on_closed(round)`` when the coordinator has closed the run's last round."""
    def on_accept(message: Message) -> None:
        topic = message.meta.get("topic")
        if topic == ROSTER and message.sender == keys.COORDINATOR:
            absent = message.meta.get("absent") or []
            on_roster(Roster(frozenset(str(a) for a in absent), bool(message.meta.get("abort")),
                             str(message.meta.get("reason") or "")))
        elif topic == STATUS and message.sender != keys.COORDINATOR and message.meta.get("state") in STATES:
            on_status(message.sender, str(message.meta["state"]), message.round)
        elif topic == CLOSED and message.sender == keys.COORDINATOR and on_closed is not None:
            on_closed(message.round)

    return channel.inbox(keys.ctl_all(channel.run_id), "ctl", expected_shapes={}, sender_in_key=False,
                         window_rounds=rounds + 1, on_accept=on_accept)
