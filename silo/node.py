"""One vehicle silo's life: start -> join -> rounds (train, publish, gather, mix, record) -> leave.

The node talks only to a :class:`proto.bus.Bus`; the same code runs in a silo OS process
over Zenoh and, phase by phase, inside the in-memory engine. DFL round k (DESIGN.md):
u local steps; publish the backbone; wait for the round-k backbones of every in-neighbour
of A(k) until the deadline (dead peers are not waited for); mix with row i of A(k), the
mass of missing neighbours given back to i; record timings. SFL round k: load the
coordinator's global model k, u local steps, publish the update.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from proto import keys
from proto.bus import Bus
from proto.inbox import Inbox
from proto.wire import Message, encode
from silo.aggregate import mix, state_hash
from runtime.settings import RunConfig
from silo.compression import StarSilo, parameter_names, stc_wire_specs
from silo.learner import LocalLearner, SplitLike, tensor_specs

Clock = Callable[[], float]
log = logging.getLogger("fedcdl.silo")
STALL_S = 300.0  # SFL: how long a silo waits for a server that has gone away


@dataclass
class RoundRecord:
    """One silo's row for one round (the columns of DESIGN.md's records)."""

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
    missed: dict[str, str] = field(default_factory=dict)   # silo id -> reason (dead | timeout)
    rejected: dict[str, int] = field(default_factory=dict)
    loss: float = float("nan")
    regression: float = float("nan")
    divergence: float = float("nan")
    backbone_hash: str = ""
    end_ns: int = 0
    t_queue: float = 0.0  # waiting for a compute slot ([run] max_concurrent_compute), not in t_train

    def as_row(self) -> dict[str, Any]:
        return asdict(self)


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


def alive_silos(bus: Bus, run_id: str) -> set[str]:
    """Sender names of the silos whose liveliness token is held."""
    names = set()
    for token in bus.alive(keys.alive_all(run_id)):
        parts = token.split("/")
        if len(parts) >= 2 and parts[-2] == "silo" and parts[-1].isdigit():
            names.add(keys.silo_name(int(parts[-1])))
    return names


def star_transit_ms(star: Any, sender: int, receiver: int) -> float:
    """Transit on a star spoke; the coordinator sits at the server node, co-located with that silo."""
    return 0.0 if sender == receiver else float(star.transit_ms(sender, receiver))


def hold_wan(config: RunConfig, messages: Any, transit_ms: Callable[[int], float]) -> float:
    """With ``--emulate-wan``, sleep until the last message's delay-model arrival time.

    A message sent at sender clock t over an edge of transit delay d arrives at t + d; on one
    machine the bytes are already here, so the receiver waits out the difference. Returns the
    seconds held (0 when emulation is off).
    """
    if not config.bus.emulate_wan:
        return 0.0
    arrival_s = 0.0
    for message in messages:
        sender = keys.silo_id_of(message.sender) if message.sender != keys.COORDINATOR else -1
        arrival_s = max(arrival_s, message.clock_ns / 1e9 + transit_ms(sender) / 1e3)
    hold = arrival_s - time.time()
    if hold > 0:
        time.sleep(hold)
    return max(0.0, hold)


def star_silo(config: RunConfig, learner: LocalLearner) -> StarSilo | None:
    """The silo's STAR state when the run compresses (SFL with codec stc); None otherwise."""
    if config.train.codec != "stc":
        return None
    if config.mode != "sfl":
        raise ValueError(f"codec stc is STAR, server-based FL's compression: use --mode sfl, not {config.mode}")
    return StarSilo(learner.backbone_arrays(), parameter_names(learner.backbone), config.train.stc_sparsity)


class SiloNode:
    def __init__(self, config: RunConfig, silo_id: int, bus: Bus, train_split: SplitLike, image_size: int,
                 secret: bytes, overlay: Any = None, on_record: Callable[[RoundRecord], None] | None = None,
                 clock: Clock = time.perf_counter) -> None:
        self.config = config
        self.silo_id = silo_id
        self.name = keys.silo_name(silo_id)
        self.bus = bus
        self.secret = secret
        self.overlay = overlay
        self.on_record = on_record
        self.clock = clock
        self.learner = LocalLearner(config, train_split, image_size, silo_id)
        specs = tensor_specs(self.learner.backbone)
        self.star_codec = star_silo(config, self.learner)  # STAR (SFL + codec stc): delta codec state, else None
        # In a ring a neighbour may legitimately run several rounds ahead: buffer up to N rounds.
        self.weights_inbox = Inbox(secret, config.run_id, kind="weights", expected_shapes=specs,
                                   window_rounds=max(2, config.silos))
        self.peer_metrics = Inbox(secret, config.run_id, kind="metrics", expected_shapes={},
                                  window_rounds=config.rounds + 1)  # out-neighbours' progress, for leave()
        self.global_inbox = Inbox(secret, config.run_id, kind="global",
                                  expected_shapes=specs if self.star_codec is None else stc_wire_specs(self.learner.backbone),
                                  allowed_senders={keys.COORDINATOR}, sender_in_key=False)
        self._pending: RoundRecord | None = None
        self._last_update: tuple[str, bytes] | None = None  # SFL: re-sent to a restarted server
        self._last_metrics: tuple[str, bytes] | None = None
        self.compute_slots: Any = None  # runtime.slots.ComputeSlots when the run caps concurrent compute
        if config.mode == "dfl" and overlay is None:
            raise ValueError("a DFL silo needs an overlay (consensus matrices)")

    # -- lifecycle -------------------------------------------------------------------------
    def sources(self) -> list[int]:
        """Every silo this one may ever receive from (the union of in-neighbours over rounds)."""
        if self.config.mode != "dfl":
            return []
        support = np.asarray(self.overlay.expected_matrix())[self.silo_id]
        return [j for j in range(len(support)) if j != self.silo_id and support[j] > 0]

    def join(self) -> None:
        """Subscribe first, then declare liveliness: a peer that sees our token can publish to us."""
        run = self.config.run_id
        self.liveness = Liveness(self.bus, run, self.config.silos, on_return=self._peers_returned)
        if self.config.mode == "dfl":
            for j in self.sources():
                self.bus.subscribe(keys.weights(run, keys.silo_name(j)), self.weights_inbox.on_message)
            for name in self._out_neighbours():
                self.bus.subscribe(keys.metrics(run, name), self.peer_metrics.on_message)
        else:
            self.bus.subscribe(keys.global_model(run), self.global_inbox.on_message)
        self.bus.declare_alive(keys.alive(run, "silo", str(self.silo_id)))
        self.bus.alive(keys.alive_all(run))  # start tracking every token of the run now, not mid-round

    def _peers_returned(self, names: set[str]) -> None:
        """A neighbour's token came back (it was stopped, or its link broke): what we published
        while it was away never reached it, so send our latest weights and metrics again. With
        them it can prove its lost round and catch up instead of timing out while we wait on it."""
        if self.config.mode != "dfl" or not names & self.expected_peers():
            return
        log.info("%s: %s back, republishing our latest weights and metrics", self.name, sorted(names))
        for message in (self._last_update, self._last_metrics):
            if message is not None:
                self.bus.publish(*message)

    def _out_neighbours(self) -> set[str]:
        """Silos that ever mix our backbone (A_ji > 0 in some round)."""
        column = np.asarray(self.overlay.expected_matrix())[:, self.silo_id]
        return {keys.silo_name(j) for j in range(len(column)) if j != self.silo_id and column[j] > 0}

    def leave(self, last_round: int, timeout_s: float | None = None) -> set[str]:
        """Before closing the session, wait until every live out-neighbour has finished
        ``last_round`` (its round metrics arrived): our last backbone is then no longer needed.
        Closing right after the last publish could drop it in flight. Returns who never finished."""
        if self.config.mode != "dfl":
            return set()
        timeout = self.config.bus.deadline_s if timeout_s is None else timeout_s
        wanted = self._out_neighbours()
        got = self.peer_metrics.wait(last_round, wanted, timeout, alive=self.liveness)
        return wanted - set(got)

    def expected_peers(self) -> set[str]:
        """Silos that must be up before round 0: every in- and out-neighbour of any round.

        Out-neighbours must have subscribed before we publish (Zenoh does not replay), and an
        in-neighbour that has not joined yet would look dead and not be waited for."""
        if self.config.mode != "dfl":
            return set()
        support = np.asarray(self.overlay.expected_matrix())
        i = self.silo_id
        return {keys.silo_name(j) for j in range(len(support)) if j != i and (support[i, j] > 0 or support[j, i] > 0)}

    # -- DFL ---------------------------------------------------------------------------------
    def local_phase(self, round_k: int) -> RoundRecord:
        """u local steps on the current backbone, then publish it for the round-k gather."""
        record = RoundRecord(self.silo_id, round_k)
        self.weights_inbox.advance(round_k)
        losses = self._train(round_k, record)
        record.loss = losses.get("loss", float("nan"))
        record.regression = losses.get("regression", float("nan"))
        record.divergence = losses.get("divergence", float("nan"))
        self._publish(keys.weights(self.config.run_id, self.name), "weights", round_k, record)
        self._pending = record
        return record

    def mix_phase(self, round_k: int, deadline_s: float | None = None) -> RoundRecord:
        """Gather round-k backbones of the in-neighbours of A(k) and mix with row i of A(k)."""
        record = self._pending if self._pending is not None and self._pending.round == round_k \
            else RoundRecord(self.silo_id, round_k)
        self._pending = None
        row = np.asarray(self.overlay.consensus_matrix(round_k))[self.silo_id]
        wanted = {keys.silo_name(j) for j in range(len(row)) if j != self.silo_id and row[j] > 0}
        start = self.clock()
        deadline = self.config.bus.deadline_s if deadline_s is None else deadline_s
        self.liveness()  # notice a neighbour that came back even in rounds where nobody is missing
        arrived = self.weights_inbox.wait(round_k, wanted, deadline, alive=self.liveness)
        hold_wan(self.config, arrived.values(), lambda sender: self.overlay.transit_ms(sender, self.silo_id))
        record.t_wait = self.clock() - start
        start = self.clock()
        received = {keys.silo_id_of(sender): msg.tensors for sender, msg in arrived.items()}
        record.bytes_rx = sum(msg.nbytes for msg in arrived.values())
        own = self.learner.backbone_arrays()
        mixed = mix(self.silo_id, row, own, received)
        self.learner.load_backbone(mixed)
        record.t_mix = self.clock() - start
        alive = self.liveness() if wanted - set(arrived) else set()
        record.heard = sorted(received)
        record.missed = {str(keys.silo_id_of(s)): self._why_missing(s, round_k, alive)
                         for s in sorted(wanted - set(arrived))}
        record.rejected = dict(self.weights_inbox.rejected)
        self.weights_inbox.advance(round_k + 1)
        return self._finish_round(record)

    def _why_missing(self, sender: str, round_k: int, alive: set[str]) -> str:
        if self.weights_inbox.newest.get(sender, -1) > round_k:
            return "ahead"
        return "timeout" if sender in alive else "dead"

    # -- SFL ---------------------------------------------------------------------------------
    def sfl_round(self, round_k: int, deadline_s: float | None = None) -> RoundRecord:
        """Load global model k, train u steps, publish the update for the server's round k."""
        record = RoundRecord(self.silo_id, round_k)
        self.global_inbox.advance(round_k)
        start = self.clock()
        deadline = self.config.bus.deadline_s if deadline_s is None else deadline_s
        message = self._await_global(round_k, deadline)
        record.t_wait = self.clock() - start
        if message is None:  # the server moved past this round without us (we were away)
            record.missed = {"coordinator": "ahead"}
            self.global_inbox.advance(round_k + 1)
            return self._finish_round(record)
        if self.overlay is not None:
            server = self.overlay.server
            hold_wan(self.config, [message], lambda _: star_transit_ms(self.overlay, server, self.silo_id))
            record.t_wait = self.clock() - start
        record.bytes_rx = message.nbytes
        start = self.clock()
        self.learner.load_backbone(self._global_from(message))
        record.t_mix = self.clock() - start
        losses = self._train(round_k, record)
        record.loss = losses.get("loss", float("nan"))
        record.regression = losses.get("regression", float("nan"))
        record.divergence = losses.get("divergence", float("nan"))
        self._publish(keys.weights(self.config.run_id, self.name), "weights", round_k, record)
        record.rejected = dict(self.global_inbox.rejected)
        self.global_inbox.advance(round_k + 1)
        return self._finish_round(record)

    def _await_global(self, round_k: int, deadline_s: float) -> Message | None:
        """Wait for global model k, through a server restart if need be.

        The server is waited for up to ``max(deadline, STALL_S)`` even while its token is gone
        (it may be restarted with --resume). When its token comes back our last update is
        published again: a resumed server may need the round it lost. Returns None when the
        server is already past round k (it republishes the current global model while it waits).
        """
        run = self.config.run_id
        token = keys.alive(run, "coordinator", "0")
        stall_end = time.monotonic() + max(deadline_s, STALL_S)
        server_was_alive = True
        while True:
            got = self.global_inbox.wait(round_k, {keys.COORDINATOR}, min(deadline_s, 1.0), alive=None)
            if keys.COORDINATOR in got:
                return got[keys.COORDINATOR]
            if self.global_inbox.newest_round({keys.COORDINATOR}) > round_k:
                return None
            server_alive = token in self.bus.alive(keys.alive_all(run))
            if server_alive and not server_was_alive:
                for message in (self._last_update, self._last_metrics):
                    if message is not None:
                        self.bus.publish(*message)
            server_was_alive = server_alive
            if time.monotonic() >= stall_end:
                raise TimeoutError(f"{self.name}: no global model for round {round_k} "
                                   f"within {max(deadline_s, STALL_S):.0f} s")

    def catch_up(self, round_k: int) -> int:
        """The round to run next: ``round_k``, or later if our peers are already further on.

        A silo that was away (restarted, or stopped and continued) sees verified messages of
        later rounds from its in-neighbours or the server and jumps to their round instead of
        timing out round after round behind them.
        """
        if self.config.mode == "dfl":
            # Messages from one publisher arrive in order, so a source seen in a later round whose
            # round-k message is not here has had it lost (we were away): only then jump.
            have = self.weights_inbox.messages(round_k)
            lost = [keys.silo_name(j) for j in self.sources() if keys.silo_name(j) not in have
                    and self.weights_inbox.newest.get(keys.silo_name(j), -1) > round_k]
            target = max([round_k] + [self.weights_inbox.newest[s] for s in lost])
        else:
            newest = self.global_inbox.newest_round({keys.COORDINATOR})
            target = max(round_k, newest)
        if target != round_k:
            log.warning("%s: peers are at round %d, jumping from round %d", self.name, target, round_k)
            self.weights_inbox.advance(target)
            self.global_inbox.advance(target)
        return target

    # -- checkpoints ---------------------------------------------------------------------------
    def save_checkpoint(self, folder: Path, round_k: int) -> Path:
        """Checkpoint after completing round ``round_k`` (weights, optimiser, RNG, sampler)."""
        from runtime.checkpoint import save_checkpoint

        tensors, meta = self.learner.checkpoint_state()
        meta.update({"silo": self.silo_id, "run_id": self.config.run_id, "mode": self.config.mode})
        return save_checkpoint(folder, round_k, tensors, meta)

    def restore(self, folder: Path, at_most_round: int | None = None) -> int:
        """Load the newest usable checkpoint; returns the round to run next (0 if none)."""
        from runtime.checkpoint import load_latest

        checkpoint = load_latest(folder, at_most_round)
        if checkpoint is None:
            log.warning("%s: no usable checkpoint in %s, starting from round 0", self.name, folder)
            return 0
        if checkpoint.meta.get("silo") != self.silo_id:
            raise ValueError(f"{checkpoint.path}: checkpoint of silo {checkpoint.meta.get('silo')}, not {self.silo_id}")
        self.learner.restore_state(checkpoint.tensors, checkpoint.meta)
        log.info("%s: resumed from %s", self.name, checkpoint.path)
        return checkpoint.round + 1

    def load_final_global(self, round_k: int, deadline_s: float | None = None) -> bool:
        """SFL: take the last global model so the silo ends on the server's weights."""
        deadline = self.config.bus.deadline_s if deadline_s is None else deadline_s
        got = self.global_inbox.wait(round_k, {keys.COORDINATOR}, deadline, alive=None)
        if keys.COORDINATOR in got:
            self.learner.load_backbone(self._global_from(got[keys.COORDINATOR]))
            return True
        return False

    def _global_from(self, message: Message) -> dict[str, np.ndarray]:
        """The global model a ``global`` message carries: the tensors (raw) or our copy plus D_k (STAR)."""
        if self.star_codec is None:
            return message.tensors
        if message.codec != "stc":
            raise ValueError(f"{self.name}: STAR run got a {message.codec!r} global message")
        return self.star_codec.receive_global(message.tensors, message.meta)

    # -- shared --------------------------------------------------------------------------------
    def _train(self, round_k: int, record: RoundRecord) -> dict[str, float]:
        """u local steps, inside a compute slot when the run caps concurrency (t_queue: the wait)."""
        slots = self.compute_slots
        if slots is None:
            start = self.clock()
            losses = self.learner.train_round(round_k)
            record.t_train = self.clock() - start
            return losses
        with slots.hold():
            record.t_queue = slots.waited_s
            start = self.clock()
            losses = self.learner.train_round(round_k)
            record.t_train = self.clock() - start
        return losses

    def _publish(self, key: str, kind: str, round_k: int, record: RoundRecord) -> None:
        start = self.clock()
        tensors, codec = self.learner.backbone_arrays(), "raw"
        if self.star_codec is not None and kind == "weights":  # STAR: C(trained - global_k), residual here
            tensors, codec = self.star_codec.encode_update(tensors), "stc"
        message = Message(kind=kind, run=self.config.run_id, round=round_k, sender=self.name,
                          clock_ns=time.time_ns(), samples=self.learner.samples,
                          tensors=tensors, codec=codec)
        data = encode(message, self.secret)
        record.t_encode = self.clock() - start
        start = self.clock()
        self._last_update = (key, data)
        self.bus.publish(key, data)
        record.t_publish = self.clock() - start
        record.bytes_tx += len(data)

    def _finish_round(self, record: RoundRecord) -> RoundRecord:
        record.backbone_hash = state_hash(self.learner.backbone_arrays())
        record.end_ns = time.time_ns()
        meta = {k: v for k, v in record.as_row().items() if k not in ("heard", "missed", "rejected")}
        meta["heard"] = record.heard
        meta["missed"] = [f"{silo}:{reason}" for silo, reason in record.missed.items()]
        message = Message(kind="metrics", run=self.config.run_id, round=record.round, sender=self.name,
                          clock_ns=record.end_ns, samples=self.learner.samples, tensors={}, meta=meta)
        self._last_metrics = (keys.metrics(self.config.run_id, self.name), encode(message, self.secret))
        self.bus.publish(*self._last_metrics)
        if self.on_record is not None:
            self.on_record(record)
        return record

    def final_hash(self) -> str:
        return state_hash(self.learner.backbone_arrays())

    def save_backbone(self, path: str | Path) -> Path:
        from safetensors.numpy import save

        from runtime.storage import atomic_write_bytes

        arrays = {name: np.ascontiguousarray(v) for name, v in self.learner.backbone_arrays().items()}
        return atomic_write_bytes(path, save(arrays, metadata={"silo": str(self.silo_id),
                                                               "model": self.config.model}))
