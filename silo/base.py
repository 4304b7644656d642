"""What every silo role shares: the learner, the channel, records, checkpoints, final weights.

A silo's life (docs/DESIGN.md, Round protocol; docs/STYLE.md, a silo's life): start -> join (subscribe,
then liveliness) -> rounds (open: train and publish; close: gather and mix, or finish) ->
checkpoint -> leave. :mod:`runtime.driver` drives the rounds, one role per process over
Zenoh, or every role of a run in lockstep on the in-memory bus; the roles only ever talk
to a :class:`proto.bus.Bus` through a :class:`proto.channel.Channel`. The DFL role is
:class:`silo.dfl.DflSilo`, the SFL role :class:`silo.sfl.SflSilo`; :data:`silo.roles.SILO_ROLES` picks one by mode.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fedcdl.proto import keys
from fedcdl.proto.bus import Bus
from fedcdl.proto.channel import Channel
from fedcdl.proto.control import Roster, listen, send_status
from fedcdl.proto.liveness import Liveness, silo_token_view, token_key, unsigned_tokens
from fedcdl.runtime.session import emulated_wan
from fedcdl.runtime.settings import RunConfig
from fedcdl.learn import exchange
from fedcdl.learn.aggregate import robustness_of, state_hash
from fedcdl.learn.learner import LocalLearner, SplitLike

Clock = Callable[[], float]
log = logging.getLogger("fedcdl.silo")
REPUBLISH_S = 2.0  # waiting for the coordinator's closed word: our last frames again this often


class RunAborted(RuntimeError):
    """The coordinator called the run off at start-up (too few silos joined)."""


class LeftOut(RuntimeError):
    """The roster names this silo absent: it came up after the join deadline."""


class WrongSecret(RuntimeError):
    """Every peer's frames fail their signature here: this process has another secret than its run."""


WRONG_SECRET_AFTER_S = 3.0  # start-up: how long a silo hears only bad signatures before it says so


class Diverged(RuntimeError):
    """This silo's weights stopped being finite; it has told the run and leaves."""


@dataclass
class RoundRecord:
    """One silo's row for one round (the columns of docs/DESIGN.md's records)."""

    silo: int
    round: int
    t_train: float = 0.0
    t_encode: float = 0.0
    t_publish: float = 0.0
    t_wait: float = 0.0
    t_mix: float = 0.0
    bytes_tx: int = 0
    bytes_rx: int = 0
    heard: list[int] = field(default_factory=list)
    missed: dict[str, str] = field(default_factory=dict)   # silo id -> reason (dead | timeout | ahead)
    rejected: dict[str, int] = field(default_factory=dict)
    loss: float = float("nan")
    regression: float = float("nan")
    divergence: float = float("nan")
    backbone_hash: str = ""
    end_ns: int = 0
    t_queue: float = 0.0  # waiting for a compute slot ([run] max_concurrent_compute), not in t_train
    t_transfer: float = 0.0  # of t_wait: the awaited message in flight (send to verified arrival; docs/CYCLE_TIME.md)
    t_flight: float = float("nan")  # mean arrival - send of the messages received, s (across hosts: clock offset too)
    t_train_cpu: float = 0.0  # of t_train: the stepping thread's own CPU (the rest: other threads ran on its core)
    cpu_s: float = 0.0  # this process's CPU, every thread, since our previous round ended (round 0: since start;
                        # the in-memory engine: every role's, they share the process)

    def as_row(self) -> dict[str, Any]:
        return asdict(self)

    def take_losses(self, losses: dict[str, float]) -> None:
        self.loss = losses.get("loss", float("nan"))
        self.regression = losses.get("regression", float("nan"))
        self.divergence = losses.get("divergence", float("nan"))


class SiloRole:
    """One silo of a run; subclasses say how a round opens and closes."""

    def __init__(self, config: RunConfig, silo_id: int, train_split: SplitLike, image_size: int,
                 secret: bytes, overlay: Any = None, on_record: Callable[[RoundRecord], None] | None = None,
                 clock: Clock = time.perf_counter, checkpoints: Path | None = None) -> None:
        self.config = config
        self.silo_id = silo_id
        self.name = keys.silo_name(silo_id)
        self.secret = secret
        self.overlay = overlay
        self.on_record = on_record
        self.clock = clock
        self.checkpoints = checkpoints  # folder of this silo's checkpoints; None: never checkpoint
        self.learner = LocalLearner(config, train_split, image_size, silo_id)
        self.own_test: SplitLike | None = None  # this silo's own test frames (the per-silo view); None: none
        self.own_val: SplitLike | None = None   # its own validation frames: the tuning criterion of personal models
        self.extra_specs = exchange.extra_specs(config.algo, self.learner.backbone)  # beside the backbone
        self.robustness = robustness_of(config)
        self.compute_slots: Any = None  # runtime.slots.ComputeSlots when the run caps concurrent compute
        self.bus: Bus | None = None
        self.channel: Channel | None = None
        self.liveness: Liveness | None = None
        self.roster: Roster | None = None
        self._closed_round = -1                # the coordinator's word: it has closed this round
        self.first_round = 0                   # the round this process starts at (a resume: later)
        self._closed = threading.Condition()
        self._forged_peers: set[str] = set()   # peers whose name only another secret's process holds
        self._cpu_mark = 0.0                   # process CPU when the last round ended (RoundRecord.cpu_s)

    # -- lifecycle -------------------------------------------------------------------------
    def connect(self, bus: Bus) -> None:
        """Attach the bus (opened after the learner is built: start-up order, see silo.process)."""
        self.bus = bus
        self.channel = Channel(bus, self.secret, self.config.bus_run, self.name,
                               wan=emulated_wan(self.config, self._transit_ms), clock=self.clock,
                               mac=self.config.bus.mac)

    def join(self) -> None:
        """Subscribe first, then declare liveliness: a peer that sees our token can publish to us."""
        assert self.bus is not None, "connect() a bus before join()"
        run = self.config.bus_run
        self.liveness = Liveness(self.bus, run, self.config.silos, on_return=self._peers_returned,
                                 refresh_after_s=self.config.bus.lease_ms / 1e3, secret=self.secret)
        self._subscribe()
        self._begin_at(self.first_round)  # before our token: a resumed silo must not drop its first round's inputs
        self._control = listen(self.channel, self.config.rounds, self._on_roster, self._on_status, self._on_closed)
        self.bus.declare_alive(token_key(self.secret, run, "silo", str(self.silo_id)))
        self.bus.alive(keys.alive_all(run))  # start tracking every token of the run now, not mid-round

    def sources(self) -> list[int]:
        """Silos whose messages we receive directly (peer mode connects to each)."""
        return []

    def expected_peers(self) -> set[str]:
        """Silos that must be up before round 0 (the coordinator always is waited for)."""
        return set()

    def allow_slow_start(self, seconds: float) -> None:
        """The first round may wait this long for its inputs (the run is still starting)."""

    def wait_until_ready(self, timeout_s: float) -> None:
        """Start-up: wait until the coordinator and every expected peer holds its token, or
        until the roster says who is absent (then only for the others), at most ``timeout_s``."""
        run = self.config.bus_run
        end = time.monotonic() + timeout_s
        while True:
            roster = self.roster
            if roster is not None and roster.abort:
                raise RunAborted(f"{self.name}: the coordinator called the run off: {roster.reason}")
            if roster is not None and self.name in roster.absent:
                raise LeftOut(f"{self.name}: up after the join deadline; the roster names it absent")
            absent = roster.absent if roster is not None else frozenset()
            if time.monotonic() - (end - timeout_s) >= WRONG_SECRET_AFTER_S:
                # a peer whose name only another secret's process holds is not coming: not
                # waited for (two impostor neighbours would otherwise wait for each other)
                forged = silo_token_view(self.bus, run, self.secret)[1] & self.expected_peers()
                if forged - absent - self._forged_peers:
                    log.warning("%s: %s held only under another secret: not waiting for it", self.name,
                                ", ".join(sorted(forged - absent - self._forged_peers)))
                self._forged_peers |= forged
                absent = absent | forged
            wanted = {token_key(self.secret, run, "coordinator", "0")}
            wanted |= {token_key(self.secret, run, "silo", str(keys.silo_id_of(s)))
                       for s in self.expected_peers() - absent}
            remaining = end - time.monotonic()
            missing = self.bus.wait_for_alive(wanted, min(1.0, max(0.0, remaining)))
            if not missing:
                self.liveness()  # the peers just confirmed count as seen: if they vanish now, they are dead
                return
            self._check_secret(time.monotonic() - (end - timeout_s))
            if remaining <= 0:
                raise TimeoutError(f"{self.name}: peers not up after {timeout_s:.0f} s and no roster: "
                                   f"{sorted(missing)}")

    def _inboxes(self) -> list:
        return [box for box in vars(self).values() if hasattr(box, "rejected") and hasattr(box, "accepted")]

    def _check_secret(self, waited_s: float) -> None:
        """Start-up: a silo that hears only frames failing their signature while its run's
        coordinator is up with another key has another secret than its run: it says so and stops."""
        if waited_s < WRONG_SECRET_AFTER_S:
            return
        boxes = self._inboxes() + ([self._control] if getattr(self, "_control", None) is not None else [])
        bad = sum(box.rejected.get("bad_signature", 0) for box in boxes)
        good = sum(box.accepted for box in boxes)
        # the coordinator is up under another key (a forged frame or token alone proves nothing)
        foreign = unsigned_tokens(self.bus, self.config.bus_run, self.secret)
        if good == 0 and bad > 0 and any("/alive/coordinator/" in t for t in foreign):
            raise WrongSecret(f"{self.name}: every frame from every peer fails its signature: another secret?")

    def after_round(self, round_k: int) -> None:
        """Checkpoint every ``checkpoint_every`` rounds and after the last one."""
        every = self.config.checkpoint_every
        if self.checkpoints is not None and every and ((round_k + 1) % every == 0
                                                       or round_k == self.config.rounds - 1):
            self.save_checkpoint(self.checkpoints, round_k)

    def leave(self, last_round: int, timeout_s: float | None = None) -> set[str]:
        """Before closing the session: wait for whoever still needs our last message; returns
        who never confirmed."""
        return set()

    # -- hooks of the roles --------------------------------------------------------------------
    def _subscribe(self) -> None:
        raise NotImplementedError

    def _transit_ms(self, sender: str) -> float:
        raise NotImplementedError

    def _begin_at(self, round_k: int) -> None:
        """Move the round inboxes to ``round_k``: a fresh inbox buffers rounds 0..window only,
        so a resumed silo's first inputs (round k, sent the moment our token shows) would be
        dropped as beyond the window and the peer then seen as ahead."""

    def _peers_returned(self, names: set[str]) -> None:
        """A peer's token came back; by default nothing is owed to it."""

    def _on_roster(self, roster: Roster) -> None:
        self.roster = roster
        self.liveness.declare_out(roster.absent - {self.name}, "absent")

    def _on_closed(self, round_k: int) -> None:
        with self._closed:
            self._closed_round = max(self._closed_round, round_k)
            self._closed.notify_all()

    def await_coordinator(self, last_round: int, timeout_s: float) -> bool:
        """Before closing the session: wait until the coordinator says it closed ``last_round``
        (it then holds our last weights and metrics), at most ``timeout_s``, whether or not its
        token is held: a paused or restarted observer catches up from what we publish, so our
        last frames stay available until it has them. They are sent again whenever its token
        comes back, and every REPUBLISH_S once the word is late. False when it never said so."""
        token = token_key(self.secret, self.config.bus_run, "coordinator", "0")
        start = time.monotonic()
        end = start + timeout_s
        next_resend = start + REPUBLISH_S
        arrivals = self.bus.token_arrivals(token)
        with self._closed:
            while self._closed_round < last_round:
                now = time.monotonic()
                if now >= end:
                    return False
                seen = self.bus.token_arrivals(token)
                if seen != arrivals or now >= next_resend:
                    arrivals, next_resend = seen, now + REPUBLISH_S
                    self._closed.release()
                    try:
                        self.channel.republish(frames=2)
                    finally:
                        self._closed.acquire()
                self._closed.wait(min(0.05, end - now))
        return True

    def _on_status(self, sender: str, state: str, round_k: int) -> None:
        if sender != self.name:
            log.warning("%s: %s is %s since round %d: not waiting for it again", self.name, sender, state, round_k)
            self.liveness.declare_out({sender}, state)

    # -- checkpoints ---------------------------------------------------------------------------
    def save_checkpoint(self, folder: Path, round_k: int) -> Path:
        """Checkpoint after completing round ``round_k`` (weights, optimiser, RNG, sampler)."""
        from fedcdl.runtime.checkpoint import save_checkpoint

        tensors, meta = self.learner.checkpoint_state()
        meta.update({"silo": self.silo_id, "run_id": self.config.run_id, "mode": self.config.mode})
        return save_checkpoint(folder, round_k, tensors, meta)

    def restore(self, folder: Path, at_most_round: int | None = None) -> int:
        """Load the newest usable checkpoint; returns the round to run next (0 if none)."""
        from fedcdl.runtime.checkpoint import load_latest

        checkpoint = load_latest(folder, at_most_round, run_id=self.config.run_id)
        if checkpoint is None:
            log.warning("%s: no usable checkpoint in %s, starting from round 0", self.name, folder)
            return 0
        if checkpoint.meta.get("silo") != self.silo_id:
            raise ValueError(f"{checkpoint.path}: checkpoint of silo {checkpoint.meta.get('silo')}, not {self.silo_id}")
        self.learner.restore_state(checkpoint.tensors, checkpoint.meta)
        log.info("%s: resumed from %s", self.name, checkpoint.path)
        return checkpoint.round + 1

    # -- shared steps of a round -----------------------------------------------------------------
    def _train(self, round_k: int, record: RoundRecord) -> None:
        """u local steps, inside a compute slot when the run caps concurrency (t_queue: the wait)."""
        slots = self.compute_slots
        with slots.hold() if slots is not None else contextlib.nullcontext():
            if slots is not None:
                record.t_queue = slots.waited_s
                if slots.overrun:
                    log.warning("%s: no compute slot freed in %.0f s (a hung holder?); round %d steps without one",
                                self.name, slots.waited_s, round_k)
            start, cpu = self.clock(), time.thread_time()
            losses = self.learner.train_round(round_k)
            record.t_train = self.clock() - start
            record.t_train_cpu = time.thread_time() - cpu
        record.take_losses(losses)
        if not self.learner.is_finite():
            send_status(self.channel, "diverged", round_k)
            raise Diverged(f"{self.name}: weights are not finite after round {round_k}'s local steps "
                           f"(loss {record.loss!r}); it leaves the run")

    def _publish_weights(self, round_k: int, record: RoundRecord,
                         encode: Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]] | None = None,
                         codec: str = "raw") -> None:
        """Publish this round's backbone (through the update codec's ``encode`` where given), with
        the extra tensors the objective exchanges (learn/exchange.py) in the same message."""
        assert self.channel is not None
        start = self.clock()
        tensors = self.learner.backbone_arrays()
        if encode is not None:
            tensors = encode(tensors)
        tensors = exchange.join(tensors, self.learner.objective.outgoing())
        prepare_s = self.clock() - start
        if self.liveness is not None:
            # a look at the tokens first: a neighbour whose link broke and re-formed while we
            # trained gets our last frames again (_peers_returned) before this one, in order, and
            # so does not take this round's frame as proof that the round it missed is lost
            self.liveness()
        sent = self.channel.send(keys.weights(self.config.bus_run, self.name), "weights", round_k, tensors,
                                 samples=self.learner.samples, codec=codec)
        record.t_encode = prepare_s + sent.t_encode
        record.t_publish = sent.t_publish
        record.bytes_tx += sent.nbytes

    def _finish_round(self, record: RoundRecord) -> RoundRecord:
        """Hash the backbone, record the round (on disk first), then publish its metrics (the
        observer's clock): a round the run heard of is a round the records hold."""
        assert self.channel is not None
        record.backbone_hash = state_hash(self.learner.backbone_arrays())
        record.end_ns = time.time_ns()
        cpu = time.process_time()
        record.cpu_s, self._cpu_mark = cpu - self._cpu_mark, cpu
        if self.on_record is not None:
            self.on_record(record)
        meta = {k: v for k, v in record.as_row().items() if k not in ("heard", "missed", "rejected")}
        meta["heard"] = record.heard
        meta["missed"] = [f"{silo}:{reason}" for silo, reason in record.missed.items()]
        self.channel.send(keys.metrics(self.config.bus_run, self.name), "metrics", record.round, {},
                          samples=self.learner.samples, meta=meta, clock_ns=record.end_ns)
        return record

    # -- final weights ---------------------------------------------------------------------------
    def final_hash(self) -> str:
        return state_hash(self.learner.backbone_arrays())

    def score_own_test(self) -> dict[str, Any] | None:
        """This silo's own final model(s) on its own test frames; None when it has none.

        Called once, after the last round: scoring runs in eval mode without gradients and
        touches no weight, BN statistic, optimiser or RNG state, so it changes no training."""
        if self.own_test is None or len(self.own_test.labels) == 0:
            return None
        from fedcdl.learn.evaluate import own_scores

        models = self.learner.objective.own_models(self.learner)
        slots = self.compute_slots  # inside a slot where the run caps compute: its memory too
        with slots.hold() if slots is not None else contextlib.nullcontext():
            return own_scores(self.silo_id, models, self.own_test, self.own_val)

    def save_own_test_scores(self, path: str | Path) -> Path | None:
        """Write :meth:`score_own_test` to ``path`` (records/own-test-<i>.json); None: nothing to score."""
        from fedcdl.runtime.storage import atomic_write_json

        scores = self.score_own_test()
        return None if scores is None else atomic_write_json(path, scores)

    def save_backbone(self, path: str | Path) -> Path:
        from fedcdl.runtime.storage import save_arrays

        return save_arrays(path, self.learner.backbone_arrays(), {"silo": str(self.silo_id), "model": self.config.model})
