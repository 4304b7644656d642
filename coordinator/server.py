"""The SFL server and the DFL observer: the coordinator's two roles on the bus.

SFL round k: publish the global model k; gather the silos' round-k updates until every
live silo has sent one or the deadline passes (at least ``min_fraction`` of them);
FedAvg weighted by sample count gives global model k+1. DFL: watch the silos' per-round
metrics to time each cycle, and every ``eval_every`` rounds average every silo's
backbone (the DFL "global model") and score it on the test set.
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
from proto.wire import Message, WireError, encode, peek_header
from silo.aggregate import average, fedavg, state_hash
from silo.compression import StarServer, parameter_names, stc_wire_specs
from silo.config import RunConfig
from silo.evaluate import evaluate_state, predict, scores
from silo.learner import ArraySplit, init_model, model_recipe, state_arrays, tensor_specs
from silo.node import Liveness, alive_silos, hold_wan, star_transit_ms


MAX_VAL_FRAMES_PER_SILO = 256  # per-silo view: first N held-out frames of each silo (bounds eval cost)


def open_val_splits(config: RunConfig) -> list[Any]:
    """Each silo's own held-out split, from the run's dataset; [] when it has none."""
    if not config.data:
        return []
    from silo.data import open_dataset

    dataset = open_dataset(config.data)
    return [dataset.val(i) for i in range(min(config.silos, dataset.num_silos))]


def score_per_silo(model: Any, val_splits: list[Any], record: "CoordinatorRecord") -> None:
    """RMSE of ``model`` (already loaded) on each silo's held-out frames, and its spread.

    The paper's claim that CDL is less biased towards any one silo is a claim about this
    spread: std and max - min over silos of the per-silo RMSE. Empty splits score NaN and
    are left out of the spread.
    """
    if not val_splits:
        return
    per_silo = []
    for split in val_splits:
        n = min(len(split.labels), MAX_VAL_FRAMES_PER_SILO)
        if n == 0:
            per_silo.append(float("nan"))
            continue
        per_silo.append(scores(predict(model, split.images[:n]), split.labels[:n]).rmse)
    finite = [v for v in per_silo if np.isfinite(v)]
    record.per_silo_rmse = per_silo
    if finite:
        record.per_silo_rmse_std = float(np.std(finite))
        record.per_silo_rmse_range = float(max(finite) - min(finite))


log = logging.getLogger("fedcdl.coordinator")
REPUBLISH_S = 2.0   # SFL: re-send the global model this often to silos still missing
STALL_S = 300.0     # SFL: how long to wait past the deadline for min_fraction of the silos


@dataclass
class CoordinatorRecord:
    """The coordinator's row for one round."""

    round: int
    cycle_time_ms: float = float("nan")
    t_wait: float = 0.0
    t_aggregate: float = 0.0
    t_eval: float = 0.0
    heard: list[int] = field(default_factory=list)
    missed: dict[str, str] = field(default_factory=dict)
    rmse: float | None = None
    mae: float | None = None
    per_silo_rmse: list[float] | None = None      # global model on each silo's own held-out frames
    per_silo_rmse_std: float | None = None
    per_silo_rmse_range: float | None = None       # max - min over silos
    global_hash: str = ""
    rejected: dict[str, int] = field(default_factory=dict)
    bytes_rx: int = 0
    bytes_tx: int = 0

    def as_row(self) -> dict[str, Any]:
        return asdict(self)


class Coordinator:
    """Shared state of both roles: the bus, a scratch model for evaluation, the inboxes."""

    def __init__(self, config: RunConfig, bus: Bus, image_size: int, secret: bytes, test_split: Any,
                 on_record: Callable[[CoordinatorRecord], None] | None = None,
                 clock: Callable[[], float] = time.perf_counter, star: Any = None) -> None:
        self.config = config
        self.star = star  # SFL: the star overlay, for --emulate-wan
        self.bus = bus
        self.secret = secret
        self.test_split = test_split
        self.on_record = on_record
        self.clock = clock
        self.num_silos = config.silos
        self.model = init_model(config.model, image_size, config.seed, model_recipe(config.train))
        specs = tensor_specs(self.model)
        window = max(2, config.silos)
        if config.mode == "sfl" and config.train.codec == "stc":
            specs = stc_wire_specs(self.model)  # STAR updates: ternary deltas + raw BN bits
        # DFL: the observer may lag the silos by many rounds while it evaluates; only eval rounds
        # are buffered (see _on_weights), so a window over the whole run stays small in memory.
        weights_window = config.rounds + 1 if config.mode == "dfl" else window
        self.weights_inbox = Inbox(secret, config.run_id, kind="weights", expected_shapes=specs,
                                   window_rounds=weights_window)
        self.metrics_inbox = Inbox(secret, config.run_id, kind="metrics", expected_shapes={},
                                   window_rounds=max(window, config.rounds + 1))
        self.global_state = state_arrays(self.model)
        self._last_broadcast: tuple[str, bytes] | None = None
        self._test_subset: Any = None
        self.records: list[CoordinatorRecord] = []
        self.silo_rows: dict[int, dict[int, dict]] = {}
        self._last_done_ns: int | None = None

    def all_silos(self) -> set[str]:
        return {keys.silo_name(i) for i in range(self.num_silos)}

    def _on_weights(self, key: str, payload: bytes) -> None:
        """Weights are kept for evaluation rounds only (the observer sees every silo's every round)."""
        if self.config.mode == "dfl":
            try:
                claimed = peek_header(payload).get("round")
            except WireError:
                claimed = None
            if isinstance(claimed, int) and not self.is_eval_round(claimed):
                return
        self.weights_inbox.on_message(key, payload)

    def join(self) -> None:
        run = self.config.run_id
        self.bus.subscribe(keys.weights_all(run), self._on_weights)
        self.bus.subscribe(keys.metrics_all(run), self.metrics_inbox.on_message)
        self.bus.declare_alive(keys.alive(run, "coordinator", "0"))
        self.bus.alive(keys.alive_all(run))  # start tracking every token of the run now
        self.liveness = Liveness(self.bus, run, self.num_silos)

    def wait_for_silos(self, timeout_s: float) -> set[str]:
        """Block until every silo is up or timeout; returns those that are.

        Up: it holds its liveliness token (it has subscribed), or we already heard from it;
        the latter covers a lost token event, and a silo of a small run on a loaded machine
        that finished and left while we were still starting."""
        waiter = getattr(self.bus, "wait_for_alive", None)  # Zenoh: re-asks the network
        run = self.config.run_id
        end = time.monotonic() + timeout_s
        while True:
            alive = alive_silos(self.bus, run)
            heard = (set(self.metrics_inbox.newest) | set(self.weights_inbox.newest)) & self.all_silos()
            up = alive | heard
            remaining = end - time.monotonic()
            if up >= self.all_silos() or remaining <= 0:
                self.liveness()  # those up now count as seen: if they vanish later, they are dead
                return up
            if waiter is not None:
                tokens = {keys.alive(run, "silo", str(keys.silo_id_of(s))) for s in self.all_silos() - up}
                waiter(tokens, min(3.0, remaining))  # it re-queries the network every second
            else:
                time.sleep(0.02)

    def advance_to(self, round_k: int) -> None:
        """A resumed run starts at ``round_k``: drop what is buffered for earlier rounds."""
        self.weights_inbox.advance(round_k)
        self.metrics_inbox.advance(round_k)

    def is_eval_round(self, round_k: int) -> bool:
        return round_k % self.config.eval_every == 0 or round_k == self.config.rounds - 1

    def _alive(self) -> set[str]:
        return self.liveness()

    def _collect_metrics(self, round_k: int, record: CoordinatorRecord, deadline_s: float) -> None:
        """Gather every silo's round-k row; the cycle ends when the last silo finished round k.

        Cycle time = (latest silo end of round k) - (latest silo end of round k-1), from the
        silos' own end stamps, so the observer's evaluation time does not distort it.
        """
        got = self.metrics_inbox.wait(round_k, self.all_silos(), deadline_s, alive=self._alive)
        ends = []
        for sender, message in got.items():
            self.silo_rows.setdefault(keys.silo_id_of(sender), {})[round_k] = dict(message.meta)
            end_ns = message.meta.get("end_ns")
            if isinstance(end_ns, int) and end_ns > 0:
                ends.append(end_ns)
        done_ns = max(ends) if ends else time.time_ns()
        if self._last_done_ns is not None:
            record.cycle_time_ms = (done_ns - self._last_done_ns) / 1e6
        self._last_done_ns = done_ns
        self.metrics_inbox.advance(round_k + 1)

    val_splits: list[Any] | None = None  # each silo's held-out frames; None: opened from config.data when first needed

    def _score(self, state: dict[str, np.ndarray], record: CoordinatorRecord) -> None:
        start = self.clock()
        result = evaluate_state(self.model, state, self._test_split_for(record.round))
        record.rmse, record.mae = result.rmse, result.mae
        if self.val_splits is None:
            self.val_splits = open_val_splits(self.config)
        score_per_silo(self.model, self.val_splits, record)
        record.t_eval = self.clock() - start

    def _test_split_for(self, round_k: int) -> Any:
        """The whole test set on the last round; before it, an evenly strided subset of at most
        ``eval_frames`` frames (the curve's points), so evaluation does not stall the observer."""
        limit = self.config.eval_frames
        total = len(self.test_split.labels)
        if round_k >= self.config.rounds - 1 or limit <= 0 or total <= limit:
            return self.test_split
        if self._test_subset is None:
            index = np.linspace(0, total - 1, limit).round().astype(np.int64)
            self._test_subset = ArraySplit(np.asarray(self.test_split.images[index]),
                                           np.asarray(self.test_split.labels[index]))
        return self._test_subset

    def _finish(self, record: CoordinatorRecord) -> CoordinatorRecord:
        record.rejected = dict(self.weights_inbox.rejected + self.metrics_inbox.rejected)
        self.records.append(record)
        if self.on_record is not None:
            self.on_record(record)
        return record

    def start_clock(self) -> None:
        """Round 0's cycle is timed from here (every silo has joined)."""
        self._last_done_ns = time.time_ns()


class SflServer(Coordinator):
    """Server-based FL: FedAvg of the silos' updates, published as the next global model."""

    star_codec: StarServer | None = None  # STAR (codec stc): downstream encoder and pending delta

    def _star(self) -> StarServer | None:
        if self.config.train.codec != "stc":
            return None
        if self.star_codec is None:  # created from global model 0, the seed-initialised one every silo holds
            self.star_codec = StarServer(self.global_state, parameter_names(self.model), self.config.train.stc_sparsity)
        return self.star_codec

    def broadcast(self, round_k: int) -> int:
        tensors, codec, meta = self.global_state, "raw", {}
        if self._star() is not None:  # STAR: D_k (global_k - global_{k-1}, compressed) + raw BN buffers
            tensors, meta = self.star_codec.broadcast_tensors(self.global_state)
            codec = "stc"
        message = Message(kind="global", run=self.config.run_id, round=round_k, sender=keys.COORDINATOR,
                          clock_ns=time.time_ns(), samples=0, tensors=tensors, codec=codec, meta=meta)
        data = encode(message, self.secret)
        self._last_broadcast = (keys.global_model(self.config.run_id), data)
        self.bus.publish(*self._last_broadcast)
        return len(data)

    def _gather_updates(self, round_k: int, deadline_s: float) -> dict[str, Message]:
        """Round-k updates of every live silo, or whatever arrived by the deadline if enough did.

        While it waits, the server re-sends the current global model every REPUBLISH_S to the
        silos it still misses (a silo that rejoined needs it). With fewer than ``min_fraction``
        arrived at the deadline it keeps waiting, and says so, for up to STALL_S.
        """
        needed = max(1, int(np.ceil(self.config.bus.min_fraction * self.num_silos)))
        start = time.monotonic()
        warned = False
        while True:
            got = self.weights_inbox.wait(round_k, self.all_silos(), REPUBLISH_S, alive=self._alive)
            elapsed = time.monotonic() - start
            missing_alive = (self.all_silos() - set(got)) & self._alive()
            if not missing_alive and len(got) >= needed:
                return got
            if elapsed >= deadline_s and len(got) >= needed:
                return got
            if elapsed >= deadline_s + STALL_S:
                raise TimeoutError(f"SFL round {round_k}: {len(got)} of {self.num_silos} updates after "
                                   f"{elapsed:.0f} s, {needed} needed (min_fraction {self.config.bus.min_fraction})")
            if elapsed >= deadline_s and not warned:
                log.warning("SFL round %d: %d of %d updates by the deadline, %d needed: waiting",
                            round_k, len(got), self.num_silos, needed)
                warned = True
            if missing_alive and self._last_broadcast is not None:
                self.bus.publish(*self._last_broadcast)

    def save_checkpoint(self, folder: Path, round_k: int) -> None:
        """The server's state after aggregating round ``round_k`` (global model k+1)."""
        import torch

        from silo.checkpoint import save_checkpoint

        tensors = {name: torch.from_numpy(np.array(value)) for name, value in self.global_state.items()}
        keep = max(2, self.config.checkpoint_every + 1)  # a whole-run resume may go back to a silo checkpoint
        save_checkpoint(folder, round_k, tensors, {"role": "sfl-server", "run_id": self.config.run_id}, keep=keep)

    def restore(self, folder: Path, at_most_round: int | None = None) -> int:
        """Load the newest usable server checkpoint; returns the round to run next (0 if none)."""
        from silo.checkpoint import load_latest

        if self.config.train.codec == "stc":
            raise ValueError("resuming a STAR (codec stc) server is not supported: its codec state is not checkpointed")
        checkpoint = load_latest(folder, at_most_round)
        if checkpoint is None:
            log.warning("no usable server checkpoint in %s, starting from round 0", folder)
            return 0
        expected = set(self.global_state)
        if set(checkpoint.tensors) != expected:
            raise ValueError(f"{checkpoint.path}: tensors do not match this run's model")
        self.global_state = {name: checkpoint.tensors[name].numpy() for name in self.global_state}
        log.info("server resumed from %s", checkpoint.path)
        return checkpoint.round + 1

    def aggregate(self, round_k: int, bytes_tx: int = 0, deadline_s: float | None = None) -> CoordinatorRecord:
        record = CoordinatorRecord(round_k, bytes_tx=bytes_tx)
        deadline = self.config.bus.deadline_s if deadline_s is None else deadline_s
        self.weights_inbox.advance(round_k)
        start = self.clock()
        got = self._gather_updates(round_k, deadline)
        if self.star is not None:
            server = self.star.server
            hold_wan(self.config, got.values(), lambda sender: star_transit_ms(self.star, sender, server))
        record.t_wait = self.clock() - start
        start = self.clock()
        updates = {keys.silo_id_of(s): m.tensors for s, m in got.items()}
        samples = {keys.silo_id_of(s): m.samples for s, m in got.items()}
        if self._star() is not None:  # STAR: global_{k+1} = global_k + C(FedAvg of the decoded deltas)
            self.global_state = self.star_codec.aggregate(self.global_state, updates, samples)
        else:
            self.global_state = fedavg(updates, samples)
        record.t_aggregate = self.clock() - start
        record.bytes_rx = sum(m.nbytes for m in got.values())
        record.heard = sorted(updates)
        alive = self._alive()
        record.missed = {str(keys.silo_id_of(s)): ("timeout" if s in alive else "dead")
                         for s in sorted(self.all_silos() - set(got))}
        record.global_hash = state_hash(self.global_state)
        self.weights_inbox.advance(round_k + 1)
        self._collect_metrics(round_k, record, deadline)
        if self.is_eval_round(round_k):
            self._score(self.global_state, record)
        return self._finish(record)


class DflObserver(Coordinator):
    """Decentralized FL: times every cycle, evaluates the average backbone on eval rounds."""

    def observe(self, round_k: int, deadline_s: float | None = None) -> CoordinatorRecord:
        record = CoordinatorRecord(round_k)
        deadline = self.config.bus.deadline_s if deadline_s is None else deadline_s
        start = self.clock()
        if self.is_eval_round(round_k):
            self.weights_inbox.advance(round_k)
            got = self.weights_inbox.wait(round_k, self.all_silos(), deadline, alive=self._alive)
            record.bytes_rx = sum(m.nbytes for m in got.values())
            record.heard = sorted(keys.silo_id_of(s) for s in got)
            states = {keys.silo_id_of(s): m.tensors for s, m in got.items()}
            record.t_wait = self.clock() - start
            if states:
                start = self.clock()
                mean_state = average(states)
                record.t_aggregate = self.clock() - start
                record.global_hash = state_hash(mean_state)
                self.global_state = mean_state
                self._score(mean_state, record)
            self.weights_inbox.advance(round_k + 1)
        self._collect_metrics(round_k, record, deadline)
        return self._finish(record)
