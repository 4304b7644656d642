"""Who of a run is up, from the liveliness tokens on a :class:`proto.bus.Bus`."""

from __future__ import annotations

from collections.abc import Callable

from proto import keys
from proto.bus import Bus


def alive_silos(bus: Bus, run_id: str) -> set[str]:
    """Sender names of the silos whose liveliness token is held."""
    names = set()
    for token in bus.alive(keys.alive_all(run_id)):
        parts = token.split("/")
        if len(parts) >= 2 and parts[-2] == "silo" and parts[-1].isdigit():
            names.add(keys.silo_name(int(parts[-1])))
    return names


class Liveness:
    """Who counts as alive for waiting purposes: a silo is dead only once its token was seen
    and then went away. A token never seen (not joined yet, or a liveliness event lost under
    load) is given the benefit of the doubt, so nobody is skipped by mistake."""

    def __init__(self, bus: Bus, run_id: str, silos: int,
                 on_return: Callable[[set[str]], None] | None = None) -> None:
        self.bus = bus
        self.run_id = run_id
        self.everyone = {keys.silo_name(i) for i in range(silos)}
        self.seen: set[str] = set()
        self.gone: set[str] = set()
        self.on_return = on_return  # called with the silos whose token came back since the last look

    def __call__(self) -> set[str]:
        current = alive_silos(self.bus, self.run_id)
        returned = self.gone & current
        self.gone = (self.gone | (self.seen - current)) - current
        self.seen |= current
        if returned and self.on_return is not None:
            self.on_return(returned)
        return current | (self.everyone - self.seen)

    def dead(self) -> set[str]:
        return self.everyone - self()
