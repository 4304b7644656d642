"""Who of a run is up, from the liveliness tokens on a :class:`proto.bus.Bus` and what the
run has declared (absent at start-up, diverged).

A process of a run signs its token: the key ends in a tag, an HMAC of (run, role, id) under
the run's secret (:func:`token_key`). Holding a token makes nobody a member: only a token
whose tag verifies counts (for waiting, the dead grace and the roster), so a process started
with another secret, or another run's on the same router, is never counted as a silo."""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Iterable

from fedcdl.proto import keys
from fedcdl.proto.bus import Bus
from fedcdl.proto.inbox import DEAD_GRACE_S


@functools.lru_cache(maxsize=4096)
def token_tag(secret: bytes, run_id: str, role: str, ident: str) -> str:
    """The signature a token of (run, role, id) carries: 128 bits of HMAC-SHA256 under the secret
    (kept once computed: every look at who is alive checks every token against it)."""
    import hashlib
    import hmac

    return hmac.new(secret, f"fedcdl-token/{run_id}/{role}/{ident}".encode(), hashlib.sha256).hexdigest()[:32]


def token_key(secret: bytes | None, run_id: str, role: str, ident: str) -> str:
    """The liveliness token key of a process of the run, signed (no secret: unsigned, for tests
    of the bus alone)."""
    return keys.alive(run_id, role, ident, token_tag(secret, run_id, role, ident) if secret else "")


def silo_tokens(bus: Bus, run_id: str, secret: bytes | None = None) -> dict[str, str]:
    """Sender name -> token key, for the silos whose liveliness token is held; with the run's
    ``secret`` only signed tokens count, every other token is ignored."""
    return silo_token_view(bus, run_id, secret)[0]


def silo_token_view(bus: Bus, run_id: str, secret: bytes | None = None) -> tuple[dict[str, str], set[str]]:
    """(the signed tokens as :func:`silo_tokens` gives them, the silos whose only token fails
    its signature): someone with another secret holds that silo's name (a run prepared twice),
    and the silo itself is not up."""
    names: dict[str, str] = {}
    claimed: set[str] = set()
    for token in bus.alive(keys.alive_all(run_id)):
        parts = token.split("/")
        if secret is None:
            if len(parts) >= 2 and parts[-2] == "silo" and parts[-1].isdigit():
                names[keys.silo_name(int(parts[-1]))] = token
        elif len(parts) >= 3 and parts[-3] == "silo" and parts[-2].isdigit():
            name = keys.silo_name(int(parts[-2]))
            if token == token_key(secret, run_id, "silo", parts[-2]):
                names[name] = token
            else:
                claimed.add(name)
    return names, claimed - set(names)


def alive_silos(bus: Bus, run_id: str, secret: bytes | None = None) -> set[str]:
    """Sender names of the silos whose (signed, given the secret) liveliness token is held."""
    return set(silo_tokens(bus, run_id, secret))


def unsigned_tokens(bus: Bus, run_id: str, secret: bytes) -> set[str]:
    """Tokens of the run whose signature does not verify: another secret's processes."""
    out = set()
    for token in bus.alive(keys.alive_all(run_id)):
        parts = token.split("/")
        if len(parts) < 3 or token != token_key(secret, run_id, parts[-3], parts[-2]):
            out.add(token)
    return out


class Liveness:
    """Who counts as alive for waiting purposes: a silo is dead once its token was seen and
    then went away, or once the run declared it out (absent from the roster, diverged). A
    token never seen (not joined yet, or a liveliness event lost under load) is given the
    benefit of the doubt, so nobody is skipped by mistake."""

    def __init__(self, bus: Bus, run_id: str, silos: int,
                 on_return: Callable[[set[str]], None] | None = None,
                 clock: Callable[[], float] = time.monotonic, refresh_after_s: float = 3.0,
                 secret: bytes | None = None) -> None:
        self.bus = bus
        self.run_id = run_id
        self.secret = secret  # given: only signed tokens count
        self.everyone = {keys.silo_name(i) for i in range(silos)}
        self.seen: set[str] = set()
        self.gone: set[str] = set()
        self.out: dict[str, str] = {}  # declared out of the run: name -> why (absent | diverged)
        self.on_return = on_return  # called with the silos whose token came back since the last look
        self.clock = clock
        self.refresh_after_s = refresh_after_s  # the lease: no live session's token is gone longer
        self._gone_since: dict[str, float] = {}
        self._declared: dict[str, int] = {}  # name -> its token's declarations heard, at the last look
        # the bus's token view at its alive_version: a wait polls this every 50 ms, and between
        # two changes of the tokens the view is the same (tokens, forged names, declarations)
        self._view: tuple[dict[str, str], set[str], dict[str, int]] | None = None
        self._view_version: int | None = None

    def _token_view(self) -> tuple[dict[str, str], set[str], dict[str, int]]:
        look = getattr(self.bus, "alive_version", None)  # a bus that keeps none: read afresh
        version = look() if look is not None else None  # read first: a change while we look moves it on
        if version is None or self._view is None or version != self._view_version:
            tokens, forged = silo_token_view(self.bus, self.run_id, self.secret)
            self._view = (tokens, forged, {name: self.bus.token_arrivals(key) for name, key in tokens.items()})
            self._view_version = version
        return self._view

    def __call__(self) -> set[str]:
        tokens, forged, arrivals = self._token_view()
        # a name held only under another secret counts as seen and gone: its owner is not up
        # (an impostor's token earns no benefit of the doubt), and a real token later is a return
        self.seen |= forged
        current = set(tokens) - set(self.out)
        # A token declared again since the last look came back even if we never saw it gone: a
        # link that broke and re-formed between two looks (what was sent meanwhile is lost, as
        # after a longer absence). A first count of 0 (seen by a get before its declaration
        # arrived) is not a return.
        declared = {name: arrivals[name] for name in current}
        redeclared = {name for name in current & self.seen
                      if self._declared.get(name, 0) >= 1 and declared[name] > self._declared[name]}
        self._declared.update(declared)
        returned = (self.gone & current) | redeclared
        now = self.clock()
        for name in (self.seen - current) - self.gone:
            self._gone_since.setdefault(name, now)
        for name in returned:
            self._gone_since.pop(name, None)
        self.gone = (self.gone | (self.seen - current)) - current
        self.seen |= current
        if returned and self.on_return is not None:
            self.on_return(returned)
        return current | (self.everyone - self.seen - set(self.out))

    def polled(self) -> Callable[[], set[str]]:
        """``self`` for one long wait: once the wait has lasted a lease, and every lease after,
        the token view is re-read from the network first. A going-away event lost under load
        (or a stale reply that put a token back) then costs a lease, not the whole deadline;
        a live session's token is never missing from a fresh view, so nobody live is dropped."""
        next_at = self.clock() + self.refresh_after_s

        def poll() -> set[str]:
            nonlocal next_at
            if self.clock() >= next_at:
                self.bus.refresh_alive(keys.alive_all(self.run_id), timeout_s=1.0)
                next_at = self.clock() + self.refresh_after_s
            return self()
        return poll

    def declare_out(self, names: Iterable[str], why: str) -> None:
        """The run says these silos take no further part: never wait for them again."""
        now = self.clock()
        for name in names:
            self.out.setdefault(name, why)
            self._gone_since.setdefault(name, now - DEAD_GRACE_S)

    def dead(self) -> set[str]:
        return self.everyone - self()

    def settled_dead(self) -> set[str]:
        """Silos gone for longer than the grace: what they sent has landed, so they are not
        waited for at all (a dead peer costs its grace once, not every round)."""
        self()
        now = self.clock()
        return {name for name, since in self._gone_since.items()
                if now - since >= DEAD_GRACE_S and (name in self.gone or name in self.out)}
