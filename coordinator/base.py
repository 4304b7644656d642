"""What the coordinator's roles share: the record, the evaluation, the cycle-time clock.

Evaluation (every ``eval_every`` rounds and the last): the model is scored on a fixed,
evenly strided subset of at most ``eval_frames`` test frames, the same frames every time,
so every point of a convergence curve means the same thing; the last round is also scored
on the whole test set (``rmse`` / ``mae``), which is the run's result and is drawn as its
own marker. With ``eval_frames = 0`` (or a test set that small) both are the whole set.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from fedcdl.proto import keys
from fedcdl.proto.bus import Bus
from fedcdl.proto.channel import Channel
from fedcdl.proto.control import Roster, listen, roster_key, send_roster
from fedcdl.proto.inbox import Inbox
from fedcdl.proto.liveness import Liveness, alive_silos, token_key
from fedcdl.runtime.session import emulated_wan
from fedcdl.runtime.allocator import release_freed_memory
from fedcdl.runtime.settings import RunConfig
from fedcdl.learn.evaluate import evaluate_state, predict, scores
from fedcdl.learn.learner import ArraySplit, init_model, model_recipe, state_arrays
from fedcdl.learn.precision import prepare_model

MAX_VAL_FRAMES_PER_SILO = 256  # per-silo view: first N held-out frames of each silo (bounds eval cost)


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
    reported: list[int] = field(default_factory=list)  # silos whose round record (metrics) reached us
    rmse: float | None = None                      # whole test set (the last round, or every eval with eval_frames 0)
    mae: float | None = None
    curve_rmse: float | None = None                # the fixed evaluation subset: the convergence curve's point
    curve_mae: float | None = None
    curve_frames: int | None = None
    per_silo_rmse: list[float] | None = None      # global model on each silo's own held-out frames
    per_silo_rmse_std: float | None = None
    per_silo_rmse_range: float | None = None       # max - min over silos
    fleet_own_test_rmse: list[float] | None = None  # last round: global model on each silo's own test frames
    fleet_own_test_mae: list[float] | None = None
    global_hash: str = ""
    rejected: dict[str, int] = field(default_factory=dict)
    bytes_rx: int = 0
    bytes_tx: int = 0

    def as_row(self) -> dict[str, Any]:
        return asdict(self)


def score_per_silo(model: Any, val_splits: list[Any], record: CoordinatorRecord) -> None:
    """RMSE of ``model`` (already loaded) on each silo's held-out frames, and its spread.

    The paper's claim that CDL is less biased towards any one silo is a claim about this
    spread: sample std (n - 1, the spread convention of every report) and max - min over
    silos of the per-silo RMSE. Empty splits score NaN and are left out of the spread.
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
        record.per_silo_rmse_std = float(np.std(finite, ddof=1)) if len(finite) > 1 else 0.0
        record.per_silo_rmse_range = float(max(finite) - min(finite))


def curve_subset(test_split: Any, eval_frames: int) -> Any:
    """The frames every curve point is scored on: at most ``eval_frames``, evenly strided."""
    total = len(test_split.labels)
    if eval_frames <= 0 or total <= eval_frames:
        return test_split
    index = np.linspace(0, total - 1, eval_frames).round().astype(np.int64)
    return ArraySplit(np.asarray(test_split.images[index]), np.asarray(test_split.labels[index]))


def score_own_tests(model: Any, own_test_splits: list[Any], record: CoordinatorRecord) -> None:
    """The fleet model (already loaded) on each silo's own test frames (NaN: a silo without)."""
    rmse, mae = [], []
    for split in own_test_splits:
        if split is None or len(split.labels) == 0:
            rmse.append(float("nan"))
            mae.append(float("nan"))
            continue
        result = scores(predict(model, split.images), split.labels)
        rmse.append(result.rmse)
        mae.append(result.mae)
    record.fleet_own_test_rmse, record.fleet_own_test_mae = rmse, mae


class Evaluator:
    """Scores states on the curve subset and, when asked, the whole test set and each silo's
    frames; on the last round also each silo's own test frames."""

    def __init__(self, config: RunConfig, image_size: int, test_split: Any, val_splits: list[Any],
                 own_test_splits: list[Any] | None = None) -> None:
        self.config = config
        self.model = prepare_model(init_model(config.model, image_size, config.seed, model_recipe(config.train)),  # precision hook:
                                   config.train.memory_format)                   # evaluation layout
        self.test_split = test_split
        self.subset = curve_subset(test_split, config.eval_frames)
        self.val_splits = val_splits
        self.own_test_splits = own_test_splits or []
        # a coordinator process of its own scores rarely: it gives the scoring's activations back
        # rather than hold them through the training rounds between (~100 MB at 200 px with freed
        # memory kept). Not in the one-process engine, whose silos would fault theirs back in.
        self.release_after_scoring = False

    def is_eval_round(self, round_k: int) -> bool:
        return round_k % self.config.eval_every == 0 or round_k == self.config.rounds - 1

    def score(self, state: dict[str, np.ndarray], record: CoordinatorRecord, clock: Callable[[], float]) -> None:
        start = clock()
        curve = evaluate_state(self.model, state, self.subset)
        record.curve_rmse, record.curve_mae, record.curve_frames = curve.rmse, curve.mae, curve.count
        if self.subset is self.test_split:
            record.rmse, record.mae = curve.rmse, curve.mae
        elif record.round >= self.config.rounds - 1:
            full = evaluate_state(self.model, state, self.test_split)
            record.rmse, record.mae = full.rmse, full.mae
        score_per_silo(self.model, self.val_splits, record)
        if record.round >= self.config.rounds - 1 and any(s is not None for s in self.own_test_splits):
            score_own_tests(self.model, self.own_test_splits, record)
        if self.release_after_scoring:
            release_freed_memory()
        record.t_eval = clock() - start


class Coordinator:
    """Shared state of the SFL server and the DFL observer: the channel, inboxes, evaluation,
    the cycle-time clock. ``overlay``: the run's overlay under the delay model (SFL's star),
    for --emulate-wan."""

    def __init__(self, config: RunConfig, bus: Bus, image_size: int, secret: bytes, test_split: Any,
                 on_record: Callable[[CoordinatorRecord], None] | None = None,
                 clock: Callable[[], float] = time.perf_counter, overlay: Any = None,
                 val_splits: list[Any] | None = None, checkpoints: Any = None,
                 own_test_splits: list[Any] | None = None) -> None:
        self.config = config
        self.checkpoints = checkpoints  # folder of the role's checkpoints (SFL server); None: none
        self.overlay = overlay
        self.bus = bus
        self.secret = secret
        self.on_record = on_record
        self.clock = clock
        self.num_silos = config.silos
        self.evaluator = Evaluator(config, image_size, test_split, val_splits or [], own_test_splits)
        self.model = self.evaluator.model
        self.global_state = state_arrays(self.model)
        self.final_state: dict[str, np.ndarray] | None = None  # the last round's aggregate: the run's model
        self.channel = Channel(bus, secret, config.bus_run, keys.COORDINATOR, clock=clock, mac=config.bus.mac,
                               wan=emulated_wan(config, self._transit_ms) if overlay is not None else None)
        self.weights_inbox: Inbox | None = None
        self.metrics_inbox: Inbox | None = None
        self.liveness: Liveness | None = None
        self.roster: Roster | None = None
        self.out: dict[str, str] = {}  # silos out of the run: name -> absent | diverged
        self.on_membership: Callable[[dict], None] | None = None  # called when who is in the run changes
        self.records: list[CoordinatorRecord] = []
        self.silo_rows: dict[int, dict[int, dict]] = {}
        self._last_done_ns: int | None = None
        self._start_round = 0

    def all_silos(self) -> set[str]:
        return {keys.silo_name(i) for i in range(self.num_silos)}

    def is_eval_round(self, round_k: int) -> bool:
        return self.evaluator.is_eval_round(round_k)

    # -- hooks of the roles ------------------------------------------------------------------
    def _weights_inbox(self) -> Inbox:
        raise NotImplementedError

    def _transit_ms(self, sender: str) -> float:
        return 0.0

    # -- lifecycle ---------------------------------------------------------------------------
    def join(self) -> None:
        run = self.config.bus_run
        self.weights_inbox = self._weights_inbox()
        self.metrics_inbox = self.channel.inbox(keys.metrics_all(run), "metrics", expected_shapes={},
                                                window_rounds=max(2, self.num_silos, self.config.rounds + 1))
        self.liveness = Liveness(self.bus, run, self.num_silos, refresh_after_s=self.config.bus.lease_ms / 1e3,
                                 secret=self.secret)
        listen(self.channel, self.config.rounds, lambda roster: None, self._on_status)
        self.bus.declare_alive(token_key(self.secret, run, "coordinator", "0"))
        self.bus.alive(keys.alive_all(run))  # start tracking every token of the run now

    def wait_for_silos(self, timeout_s: float, exited: Callable[[], set[str]] = set) -> set[str]:
        """Block until every silo is up, or every one not up has exited (``exited()``: the
        launcher's word), or timeout; returns those that are up.

        Up: it holds its liveliness token (it has subscribed), or we already heard from it;
        the latter covers a lost token event, and a silo of a small run on a loaded machine
        that finished and left while we were still starting."""
        run = self.config.bus_run
        end = time.monotonic() + timeout_s
        while True:
            alive = alive_silos(self.bus, run, self.secret)
            heard = (set(self.metrics_inbox.newest) | set(self.weights_inbox.newest)) & self.all_silos()
            up = alive | heard
            remaining = end - time.monotonic()
            if up | exited() >= self.all_silos() or remaining <= 0:
                self.liveness()  # those up now count as seen: if they vanish later, they are dead
                return up
            tokens = {token_key(self.secret, run, "silo", str(keys.silo_id_of(s))) for s in self.all_silos() - up}
            self.bus.wait_for_alive(tokens, min(1.0, remaining))

    def settle_roster(self, join_deadline_s: float, exited: Callable[[], set[str]] = set) -> Roster:
        """End start-up: wait for the silos (at most the join deadline), then tell the run who
        is absent, or call it off when fewer than ``[run] min_silos`` are up."""
        started = time.monotonic()
        up = self.wait_for_silos(join_deadline_s, exited)
        needed = self.config.needed_silos()
        absent = frozenset(self.all_silos() - up)
        reason = ""
        if len(up) < needed:
            reason = (f"{len(up)} of {self.num_silos} silos up within the join deadline "
                      f"({join_deadline_s:.0f} s), {needed} needed ([run] min_silos)")
        self.roster = Roster(absent, abort=bool(reason), reason=reason)
        self.liveness.declare_out(absent, "absent")
        self.out.update({name: "absent" for name in absent})
        send_roster(self.channel, self.roster)
        self._membership_changed(join_s=time.monotonic() - started)
        return self.roster

    def membership(self) -> dict[str, Any]:
        """Who took part: the silos out of the run and why (records/membership.json)."""
        return {"absent": sorted(keys.silo_id_of(s) for s, why in self.out.items() if why == "absent"),
                "out": {str(keys.silo_id_of(s)): why for s, why in sorted(self.out.items())},
                "abort": self.roster.reason if self.roster is not None and self.roster.abort else ""}

    def _membership_changed(self, **extra: Any) -> None:
        if self.on_membership is not None:
            self.on_membership({**self.membership(), **extra})

    def _on_status(self, sender: str, state: str, round_k: int) -> None:
        if sender in self.all_silos() and sender not in self.out:
            self.out[sender] = state
            self.liveness.declare_out({sender}, state)
            self._membership_changed()

    def advance_to(self, round_k: int) -> None:
        """A resumed run starts at ``round_k``: drop what is buffered for earlier rounds."""
        self._start_round = round_k
        self.weights_inbox.advance(round_k)
        self.metrics_inbox.advance(round_k)

    def start_clock(self) -> None:
        """Round 0's cycle is timed from here (every silo has joined)."""
        self._last_done_ns = time.time_ns()

    # -- the driver's hooks -------------------------------------------------------------------
    def catch_up(self, round_k: int) -> int:
        return round_k

    def open_round(self, round_k: int) -> None:
        """The coordinator opens every round (SFL: and broadcasts); the roster goes out again,
        so a silo that came up late learns it is out."""
        if self.roster is not None:
            self.channel.republish([roster_key(self.config.bus_run)])

    def after_round(self, round_k: int) -> None:
        """Per-round bookkeeping after the round closed (SFL: the server's checkpoint)."""

    def finish(self, rounds: int) -> None:
        """After the last round (SFL: the final global model)."""

    # -- shared steps of a round ----------------------------------------------------------------
    def _alive(self) -> set[str]:
        return self.liveness()

    def _collect_metrics(self, round_k: int, record: CoordinatorRecord, deadline_s: float) -> None:
        """Gather every silo's round-k row; the cycle ends when the last silo finished round k.

        Cycle time = (latest silo end of round k) - (latest silo end of round k-1), from the
        silos' own end stamps, so the observer's evaluation time does not distort it.
        """
        got = self.channel.gather(self.metrics_inbox, round_k, self.all_silos(), deadline_s, alive=self.liveness,
                                  hold=False).messages
        ends = []
        record.reported = sorted(keys.silo_id_of(sender) for sender in got)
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

    def _score(self, state: dict[str, np.ndarray], record: CoordinatorRecord) -> None:
        self.evaluator.score(state, record, self.clock)

    def _finish(self, record: CoordinatorRecord) -> CoordinatorRecord:
        record.rejected = dict(self.weights_inbox.rejected + self.metrics_inbox.rejected)
        self.records.append(record)
        if self.on_record is not None:
            self.on_record(record)
        return record


def val_splits_of(dataset: Any, silos: int) -> list[Any]:
    """Each silo's own held-out frames (the per-silo view); [] for a dataset without them."""
    if not hasattr(dataset, "val"):
        return []
    return [dataset.val(i) for i in range(min(silos, getattr(dataset, "num_silos", silos)))]


def own_test_splits_of(dataset: Any, silos: int) -> list[Any]:
    """Each silo's own test frames (None for a silo or dataset without them)."""
    own = getattr(dataset, "own_test", None)
    if own is None:
        return []
    return [own(i) for i in range(min(silos, getattr(dataset, "num_silos", silos)))]


def baselines(dataset: Any) -> dict[str, dict[str, float]]:
    """Random and Constant on the test set, from the union of the silos' training labels."""
    from fedcdl.learn.evaluate import constant_baseline, random_baseline

    train = dataset.union_train().labels
    test = dataset.test().labels
    return {"random": random_baseline(train, test).as_dict(), "constant": constant_baseline(train, test).as_dict()}


def write_run_facts(layout: Any, config: RunConfig, model: Any, dataset: Any, wall_s: float,
                    backbone_hashes: dict[str, str], final_state: dict[str, np.ndarray] | None,
                    extra: dict[str, Any] | None = None) -> None:
    """The final global model and records/run.json (what the report reads besides the records).

    ``final_state``: the aggregate of the run's last round, None when the run has none (called
    off, the last round never aggregated or observed): then no global model is written, never
    an initial or an earlier round's one. The file is written once, atomically: one already
    there (a finished run) is never replaced."""
    import logging

    from fedcdl.runtime.report import write_run_meta
    from fedcdl.runtime.storage import save_arrays
    from fedcdl.learn.aggregate import state_hash
    from fedcdl.learn.learner import exchanged_float_count, run_parameter_count

    global_hash = None if final_state is None else state_hash(final_state)
    # run.json first, the model second: the model marks the run finished (RunDir.finished), so
    # a coordinator stopped between the two is resumed and writes both again, and one stopped
    # after the model leaves run.json for the summary a resume writes from the records
    write_run_meta(layout, {
        "params": run_parameter_count(model, config.algo),
        "exchanged_floats": exchanged_float_count(model, config.algo),
        "wall_s": wall_s, "image_size": dataset.image_size, "test_frames": len(dataset.test().labels),
        "baselines": baselines(dataset), "backbone_hashes": backbone_hashes, "global_hash": global_hash,
        **(extra or {}),
    })
    if final_state is not None:
        if layout.global_backbone.exists():
            logging.getLogger("fedcdl.coordinator").error(
                "%s exists already (a finished run's model): left as it is", layout.global_backbone)
        else:
            save_arrays(layout.global_backbone, final_state,
                        {"model": config.model, "image_size": str(dataset.image_size), "run": config.run_id})
