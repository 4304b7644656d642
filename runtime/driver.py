"""The round driver: the one loop that runs every role of every mode.

A role (a DFL or SFL silo, the SFL server, the DFL observer, the CLL learner) has five
hooks; the driver calls them round by round:

    catch_up(k) -> k'      the round to run next (later than k if its peers moved on)
    open_round(k)          the coordinator opens a round (SFL: the broadcast), a silo trains
                           and publishes (SFL: after loading the global model)
    close_round(k) -> rec  a silo gathers and mixes (DFL) or finishes its record; the
                           coordinator aggregates or observes, last
    after_round(k)         checkpoints
    finish(rounds)         after the last round (SFL: the final global model, down then in)

One process over Zenoh drives its one role; the in-memory engine drives every role of a
run in lockstep with the same loop: the coordinator opens first and closes last, so each
phase finds the messages it waits for already delivered, and a seeded run steps exactly as
its processes do.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol


class Role(Protocol):
    def catch_up(self, round_k: int) -> int: ...

    def open_round(self, round_k: int) -> None: ...

    def close_round(self, round_k: int) -> Any: ...

    def after_round(self, round_k: int) -> None: ...

    def finish(self, rounds: int) -> None: ...


Progress = Callable[[int, Any], None]


def drive(silos: Sequence[Role], coordinator: Role | None, rounds: int, start_round: int = 0,
          progress: Progress | None = None) -> int:
    """Run rounds ``start_round`` .. ``rounds - 1`` of the given roles, then ``finish``;
    ``progress(k, record)`` after each round (the coordinator's record where there is one).
    Returns the number of rounds run."""
    opening = ([coordinator] if coordinator is not None else []) + list(silos)
    closing = list(silos) + ([coordinator] if coordinator is not None else [])
    k, done = start_round, 0
    while k < rounds:
        k = max(role.catch_up(k) for role in opening)
        if k >= rounds:
            break
        for role in opening:
            role.open_round(k)
        record = None
        for role in closing:
            record = role.close_round(k)
        for role in opening:
            role.after_round(k)
        if progress is not None:
            progress(k, record)
        done += 1
        k += 1
    for role in opening:
        role.finish(rounds)
    return done
