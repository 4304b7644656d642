"""Summaries and plots of a run, rebuilt from what the run directory holds.

``finalize`` is called by every launcher at the end of a run and by ``fedcdl report``:
it reads config.toml, records/*.jsonl and records/run.json, and writes summary.json and
plots/*.png. Nothing in a summary is computed anywhere else.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from fedcdl.runtime.cycle import clock_note, cycle_breakdown
from fedcdl.runtime.rundir import RunDir, percentiles, write_summary
from fedcdl.runtime.settings import RunConfig
from fedcdl.runtime.storage import atomic_write_json


def run_meta_path(run_dir: RunDir) -> Path:
    return run_dir.records / "run.json"


def write_run_meta(run_dir: RunDir, meta: dict[str, Any]) -> None:
    atomic_write_json(run_meta_path(run_dir), meta)


def read_run_meta(run_dir: RunDir) -> dict[str, Any] | None:
    """records/run.json, written when a run ends normally; None for a run that did not."""
    path = run_meta_path(run_dir)
    if not path.exists():
        return None
    return json.loads(path.read_text())


def simulated_cycle_time_ms(config: RunConfig, model_bits: float, compute_ms: float) -> float | None:
    """Cycle time of the run's overlay under the delay model, with the run's model size and compute time."""
    if config.mode == "cll":
        return None
    from fedcdl.topologies import DelayModel, build_overlay

    overlay_name = "star" if config.mode == "sfl" else config.overlay
    delay = DelayModel(model_bits=model_bits, compute_ms=compute_ms)
    overlay = build_overlay(config.topology, overlay_name, delay=delay, seed=config.seed,
                            matcha_budget=config.matcha_budget)
    return float(overlay.cycle_time_ms)


def _failures(run_dir: RunDir) -> dict[str, dict[str, Any]]:
    """Processes the launcher saw exit non-zero (records/failures.json): name -> exit, why."""
    from fedcdl.runtime.session import exit_reason

    facts = run_dir.failed_processes()
    return {name: fact if isinstance(fact, dict) else {"exit": fact, "why": exit_reason(int(fact))}
            for name, fact in facts.items()}


def _membership(run_dir: RunDir) -> dict[str, Any]:
    try:
        return json.loads(run_dir.membership.read_text())
    except (FileNotFoundError, ValueError):
        return {}


def run_status(finished_normally: bool, summary: dict[str, Any], failures: dict, membership: dict) -> str:
    """complete: every round of every process is recorded (each silo's, and the observer's or
    server's), with a finite result; degraded: a finite result, but some round of some process
    is missing (a silo out, failed, hung or skipping rounds; the observer missing rounds);
    failed: no silo finished, the run did not finish, was called off, or has no finite result."""
    result_ok = all(isinstance(v, float) and np.isfinite(v) for v in (summary.get("rmse"), summary.get("mae")))
    silos_finished = [name for name, outcome in summary["processes"].items()
                      if name.startswith("silo-") and outcome.startswith("finished")]
    if not finished_normally or not result_ok or membership.get("abort") or "coordinator" in failures:
        return "failed"
    if summary.get("mode") != "cll" and not silos_finished:
        return "failed"
    if failures or membership.get("out") or any(outcome != "finished" for outcome in summary["processes"].values()):
        return "degraded"
    if summary.get("observer_missed_rounds") or (summary.get("mode") != "cll" and any(
            int(done) < summary.get("rounds", 0) for done in (summary.get("rounds_completed") or {}).values())):
        return "degraded"
    return "complete"


def observer_missed_rounds(config: RunConfig, coord_rows: list[dict], silo_rows: dict[int, list[dict]]) -> list[int]:
    """Rounds the coordinator did not record: no row, or (DFL) a row that heard no silo's
    report while some silo recorded the round, or an evaluation round it could not score."""
    if config.mode == "cll":
        return []
    by_round = {int(r["round"]): r for r in coord_rows}
    recorded = {int(r["round"]) for rows in silo_rows.values() for r in rows}
    missed = []
    for k in range(config.rounds):
        row = by_round.get(k)
        if row is None:
            missed.append(k)
        elif config.mode == "dfl" and ((not row.get("reported") and k in recorded)
                                       or (_is_eval_round(config, k) and row.get("curve_rmse") is None
                                           and row.get("rmse") is None)):
            missed.append(k)
    return missed


def _is_eval_round(config: RunConfig, k: int) -> bool:
    return k % config.eval_every == 0 or k == config.rounds - 1


def process_outcomes(config: RunConfig, failures: dict[str, dict[str, Any]], membership: dict[str, Any],
                     completed: dict[str, int], finished_normally: bool,
                     last_round: dict[str, int] | None = None) -> dict[str, str]:
    """Every process of the run and how it ended: finished, absent, diverged, hung, killed, ...

    A silo that recorded the last round but not every round was away (stopped, or waiting out
    lost messages) and caught up with its peers: it finished, with rounds skipped."""
    last_round = last_round or {}
    out = {f"silo-{silo}": why for silo, why in (membership.get("out") or {}).items()}
    names = ["coordinator"] + [f"silo-{i}" for i in range(config.silos)] if config.mode != "cll" else ["trainer"]
    outcomes = {}
    for name in names:
        if name in failures:
            outcomes[name] = failures[name]["why"]
        elif name in out:
            outcomes[name] = out[name]
        elif name.startswith("silo-") and completed.get(name.split("-")[1], 0) < config.rounds:
            done = completed.get(name.split("-")[1], 0)
            outcomes[name] = (f"finished, {config.rounds - done} of {config.rounds} rounds skipped (caught up)"
                              if last_round.get(name.split("-")[1]) == config.rounds - 1
                              else f"stopped after {done} of {config.rounds} rounds")
        else:
            outcomes[name] = "finished" if finished_normally else "unknown"
    return outcomes


def finalize(run_dir: RunDir | str | Path, plots: bool = True, plot_format: str = "png") -> dict[str, Any]:
    run_dir = run_dir if isinstance(run_dir, RunDir) else RunDir(Path(run_dir))
    config = RunConfig.load(run_dir.config)
    meta = read_run_meta(run_dir)
    finished_normally = meta is not None
    meta = meta or {}
    coord_rows = run_dir.coordinator_rows()
    silo_rows = run_dir.silo_rows(config.silos)
    scored = curve_rows(coord_rows)
    # the result is the last round's whole-test-set score, never an earlier round's
    finals = [r for r in coord_rows if r.get("rmse") is not None and r.get("round") == config.rounds - 1]
    last = finals[-1] if finals else {}
    if not last and isinstance(meta.get("final"), dict):  # scored from the silos' final backbones
        last = meta["final"]
    last_scored = scored[-1] if scored else {}
    cycle_times = [r.get("cycle_time_ms") for r in coord_rows]
    train_ms = [float(r["t_train"]) * 1e3 for rows in silo_rows.values() for r in rows if "t_train" in r]
    compute_ms = float(np.mean(train_ms)) if train_ms else None
    simulated = None
    if compute_ms is not None and meta.get("exchanged_floats"):
        model_bits = 32.0 * meta["exchanged_floats"]
        sent = bytes_per_round(coord_rows, silo_rows)["silo_tx"]
        if config.train.codec == "stc" and sent:  # STAR: the delay model sees the compressed message
            model_bits = 8.0 * sent
        simulated = simulated_cycle_time_ms(config, model_bits, compute_ms)
    failures = _failures(run_dir)
    membership = _membership(run_dir)
    missed: dict[str, int] = {}
    rejected: dict[str, int] = {}
    for rows in silo_rows.values():
        for row in rows:
            for silo in row.get("missed", {}):
                missed[silo] = missed.get(silo, 0) + 1
        if rows:
            for reason, count in rows[-1].get("rejected", {}).items():
                rejected[reason] = rejected.get(reason, 0) + int(count)
    summary: dict[str, Any] = {
        "mode": config.mode, "algo": config.algo, "model": config.model, "topology": config.topology,
        "overlay": "star" if config.mode == "sfl" else (config.overlay if config.mode == "dfl" else None),
        "silos": config.silos, "rounds": config.rounds, "local_steps": config.train.local_steps,
        "seed": config.seed, "bus": config.bus.kind, "run_id": config.run_id,
        "params": meta.get("params"), "exchanged_floats": meta.get("exchanged_floats"),
        "rmse": last.get("rmse"), "mae": last.get("mae"), "eval_round": last.get("round"),
        "wall_s": meta.get("wall_s"), "data": config.data, "test_frames": meta.get("test_frames"),
        "baselines": meta.get("baselines", {}),
        "cycle_time_ms_measured": percentiles(cycle_times),
        "cycle_time_breakdown_ms": cycle_breakdown(silo_rows),
        "cycle_time_clock": clock_note(config),  # which clocks the breakdown's transfer is on
        "compute_ms_per_round": compute_ms,
        "cycle_time_ms_simulated": simulated,
        "backbone_hashes": meta.get("backbone_hashes", {}),
        "global_hash": meta.get("global_hash"),
        "rounds_completed": {str(i): len(rows) for i, rows in silo_rows.items()},
        "observer_missed_rounds": observer_missed_rounds(config, coord_rows, silo_rows),
        "missed_rounds_by_silo": missed,
        "rejected_messages": rejected,
        "failed": {name: fact["why"] for name, fact in failures.items()},
        "absent": membership.get("absent", []),
        # every point on the same frames: the fixed evaluation subset (curve_frames of them)
        "rmse_curve": [[r["round"], curve_value(r, "rmse")] for r in scored],
        "mae_curve": [[r["round"], curve_value(r, "mae")] for r in scored],
        "curve_frames": last_scored.get("curve_frames", meta.get("test_frames")),
        "per_silo_rmse": last_scored.get("per_silo_rmse"),
        "per_silo_rmse_std": last_scored.get("per_silo_rmse_std"),
        "per_silo_rmse_range": last_scored.get("per_silo_rmse_range"),
        "codec": config.train.codec,
        "optimizer": config.train.optimizer,  # adam | sgd (SCAFFOLD / tracking's literal setting)
        "momentum": config.train.momentum,  # sgd's heavy-ball momentum (0: plain SGD)
        "bytes_per_round": bytes_per_round(coord_rows, silo_rows),
        "objective_settings": objective_settings(config),
    }
    last_round = {str(i): max((int(r["round"]) for r in rows), default=-1) for i, rows in silo_rows.items()}
    own_last = next((r for r in reversed(coord_rows) if r.get("fleet_own_test_rmse") is not None), {})
    summary["views"] = evaluation_views(summary, own_last, read_own_test_scores(run_dir, config.silos))
    summary["processes"] = process_outcomes(config, failures, membership, summary["rounds_completed"],
                                            finished_normally, last_round)
    summary["status"] = run_status(finished_normally, summary, failures, membership)
    summary.update(meta.get("extra", {}))
    write_summary(run_dir, summary)
    if plots and os.environ.get("FEDCDL_PLOTS", "1") != "0":  # FEDCDL_PLOTS=0: no PNGs (the test suite)
        digest = plot_inputs_digest(coord_rows, silo_rows, summary) + f".{plot_format}"
        if not plots_current(run_dir, digest):
            written = write_plots(run_dir, coord_rows, silo_rows, summary, plot_format)
            atomic_write_json(run_dir.plots / PLOT_STAMP, {"digest": digest, "plots": [p.name for p in written]})
    return summary


VIEW_NAMES = {
    "fleet_pooled": "fleet model on pooled test",      # the global model on the shared test set
    "fleet_own": "fleet model on own test",            # the global model on each silo's own test frames
    "own_own": "own model on own test",                # each silo's own final model on its own test frames
    "sub_own": "own sub-network on own test",          # CDL: each silo's sub-network on its own test frames
    "own_val": "own model on own validation",          # each silo's own final model on its validation frames (tuning)
}
"""The evaluation views every summary carries (``summary["views"][key]["name"]`` is the name)."""


def read_own_test_scores(run_dir: RunDir, silos: int) -> dict[int, dict[str, Any]]:
    """records/own-test-<i>.json of every silo that wrote one (a silo that left early has none)."""
    found = {}
    for silo in range(silos):
        try:
            found[silo] = json.loads(run_dir.own_test_scores(silo).read_text())
        except (FileNotFoundError, ValueError):
            continue
    return found


def _finite(value: Any) -> float | None:
    return float(value) if isinstance(value, (int, float)) and np.isfinite(value) else None


def silo_view(name: str, rmse: list[float | None], mae: list[float | None]) -> dict[str, Any]:
    """One per-silo view: each silo's RMSE / MAE (None: not scored), their mean over silos, the
    worst silo, and the spread (sample std over silos, n - 1: the one spread convention)."""
    rmse = [_finite(v) for v in rmse]
    mae = [_finite(v) for v in mae]
    scored = [v for v in rmse if v is not None]
    maes = [v for v in mae if v is not None]
    return {"name": name, "per_silo_rmse": rmse, "per_silo_mae": mae, "silos": len(scored),
            "rmse": float(np.mean(scored)) if scored else None,
            "mae": float(np.mean(maes)) if maes else None,
            "worst_rmse": max(scored) if scored else None,
            "worst_silo": rmse.index(max(scored)) if scored else None,
            "spread_rmse": float(np.std(scored, ddof=1)) if len(scored) > 1 else (0.0 if scored else None)}


def evaluation_views(summary: dict[str, Any], fleet_own: dict[str, Any],
                     own: dict[int, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """The summary's evaluation views (VIEW_NAMES), side by side: the fleet model on the pooled
    test set, the fleet model on each silo's own test frames (the coordinator's last
    evaluation), and each silo's own final model (CDL: and its sub-network) on its own test
    frames (what the silos scored themselves, records/own-test-<i>.json). Views without
    scores are left out."""
    views: dict[str, dict[str, Any]] = {"fleet_pooled": {
        "name": VIEW_NAMES["fleet_pooled"], "rmse": summary.get("rmse"), "mae": summary.get("mae"),
        "frames": summary.get("test_frames")}}
    silos = int(summary.get("silos") or 0)
    if fleet_own.get("fleet_own_test_rmse") is not None:
        views["fleet_own"] = silo_view(VIEW_NAMES["fleet_own"], fleet_own["fleet_own_test_rmse"],
                                       fleet_own.get("fleet_own_test_mae") or [])
    for key, model, frames in (("own_own", "model", "test"), ("sub_own", "sub_network", "test"),
                               ("own_val", "model", "val")):
        scored = {i: facts if frames == "test" else facts.get(frames) or {} for i, facts in own.items()}
        per = {i: s.get("models", {}).get(model) for i, s in scored.items()}
        if any(v for v in per.values()):
            views[key] = silo_view(VIEW_NAMES[key], [(per.get(i) or {}).get("rmse") for i in range(silos)],
                                   [(per.get(i) or {}).get("mae") for i in range(silos)])
            views[key]["frames"] = {str(i): s.get("frames") for i, s in sorted(scored.items())}
    return views


PLOT_STAMP = "inputs.sha256"  # plots/: the digest of what the PNGs beside it were drawn from, and their names


def plots_current(run_dir: RunDir, digest: str) -> bool:
    """Whether the PNGs of ``plots/`` were drawn from inputs with this digest and are all still there."""
    try:
        stamp = json.loads((run_dir.plots / PLOT_STAMP).read_text())
        return stamp["digest"] == digest and all((run_dir.plots / name).is_file() for name in stamp["plots"])
    except (OSError, ValueError, KeyError, TypeError):
        return False  # no stamp, or not one we wrote: draw


def plot_inputs_digest(coord_rows: list[dict], silo_rows: dict[int, list[dict]], summary: dict[str, Any]) -> str:
    """What the plots are drawn from: records and summary, less the process outcomes (the launcher
    adds those after the coordinator has plotted). Same digest, same PNGs: they are not drawn twice."""
    drawn = {k: v for k, v in summary.items() if k not in ("processes", "status")}
    text = json.dumps([coord_rows, {str(k): v for k, v in silo_rows.items()}, drawn], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()
def objective_settings(config: RunConfig) -> dict[str, Any]:
    """The run's ``[method.<algo>]`` settings (CDL's reading, MOON's mu and tau, ...; a launched
    run's config spells out every one), so a summary says which reading it measured."""
    return dict(config.method.get(config.algo, {}))


def curve_rows(coord_rows: list[dict]) -> list[dict]:
    """The coordinator rows that carry a convergence-curve point."""
    return [r for r in coord_rows if r.get("curve_rmse") is not None or r.get("rmse") is not None]


def curve_value(row: dict, metric: str) -> float:
    """A row's curve point: its score on the fixed subset (records before the subset field:
    the one score they have)."""
    value = row.get(f"curve_{metric}")
    return row[metric] if value is None else value


def bytes_per_round(coord_rows: list[dict], silo_rows: dict[int, list[dict]]) -> dict[str, float | None]:
    """Mean bytes one silo sends / receives per round, and the coordinator's (SFL: the broadcast)."""
    def mean(values: list[float]) -> float | None:
        return float(np.mean(values)) if values else None

    rows = [row for rows in silo_rows.values() for row in rows]
    return {"silo_tx": mean([float(r["bytes_tx"]) for r in rows if "bytes_tx" in r]),
            "silo_rx": mean([float(r["bytes_rx"]) for r in rows if "bytes_rx" in r]),
            "coordinator_tx": mean([float(r.get("bytes_tx", 0)) for r in coord_rows]),
            "coordinator_rx": mean([float(r.get("bytes_rx", 0)) for r in coord_rows])}


def write_plots(run_dir: RunDir, coord_rows: list[dict], silo_rows: dict[int, list[dict]],
                summary: dict[str, Any], plot_format: str = "png") -> list[Path]:
    """plots/convergence, cycle_time and per_silo in ``plot_format`` (png, svg or pdf)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fedcdl.runtime.plots import integer_axis, legend_outside, run_title, save_figure

    title = run_title(summary)
    written = []
    evals = curve_rows(coord_rows)
    constant = (summary.get("baselines") or {}).get("constant", {}).get("rmse")
    if evals:
        frames = summary.get("curve_frames")
        fig, ax = plt.subplots(figsize=(6.5, 3.8))
        rounds = [r["round"] for r in evals]
        for metric, marker in (("rmse", "o"), ("mae", "s")):
            line, = ax.plot(rounds, [curve_value(r, metric) for r in evals], marker=marker, markersize=3,
                            label=f"{metric.upper()}, the same {frames} test frames at every point")
            final = summary.get(metric)
            if final is not None and summary.get("eval_round") is not None and frames != summary.get("test_frames"):
                ax.plot([summary["eval_round"]], [final], marker="*", markersize=12, linestyle="none",
                        color=line.get_color(), label=f"{metric.upper()}, whole test set "
                                                      f"({summary.get('test_frames')} frames), final")
        if constant is not None:
            ax.axhline(constant, color="grey", linestyle=":", label="Constant baseline (training mean), RMSE")
        ax.set_xlabel("round")
        integer_axis(ax.xaxis)
        ax.set_ylabel("error of the fleet model (steering units)")
        ax.set_title(f"Convergence: {title}", fontsize=9, wrap=True)
        legend_outside(ax, fontsize=7)
        ax.grid(alpha=0.3)
        written.append(save_figure(fig, run_dir.plots / "convergence", plot_format))
        plt.close(fig)
    cycles = [(r["round"], r["cycle_time_ms"]) for r in coord_rows
              if r.get("cycle_time_ms") is not None and np.isfinite(r["cycle_time_ms"])]
    if cycles or silo_rows:
        written.append(plot_cycle_time(plt, run_dir.plots / "cycle_time", cycles, silo_rows, summary,
                                       f"Cycle time: {title}", plot_format))
    per_silo = [r for r in evals if r.get("per_silo_rmse")]
    views = summary.get("views") or {}
    if per_silo or any(k in views for k in ("own_own", "fleet_own")):
        fig, (left, right) = plt.subplots(1, 2, figsize=(11, 3.8))
        bars = [(VIEW_NAMES[k], views[k]["per_silo_rmse"]) for k in ("own_own", "sub_own", "fleet_own") if k in views]
        if not bars and per_silo:
            bars = [("fleet model on each silo's validation frames", per_silo[-1]["per_silo_rmse"])]
        silos = max(len(values) for _, values in bars)
        width = 0.8 / len(bars)
        for k, (label, values) in enumerate(bars):
            heights = [np.nan if v is None else v for v in values]
            left.bar(np.arange(len(heights)) + (k - (len(bars) - 1) / 2) * width, heights, width=width, label=label)
        if summary.get("rmse") is not None:
            left.axhline(summary["rmse"], color="black", linestyle="--", label=VIEW_NAMES["fleet_pooled"])
        if constant is not None:
            left.axhline(constant, color="grey", linestyle=":", label="Constant baseline, pooled test")
        left.set_xticks(np.arange(silos), [f"silo {i}" for i in range(silos)], fontsize=7, rotation=45, ha="right")
        left.set_ylabel("RMSE on the silo's own frames")
        left.set_title("final models, silo by silo", fontsize=9)
        left.grid(alpha=0.3, axis="y")
        legend_outside(left, fontsize=7)
        if per_silo:
            rounds = [r["round"] for r in per_silo]
            curves = np.asarray([r["per_silo_rmse"] for r in per_silo], dtype=np.float64)
            colours = plt.get_cmap("tab20")
            for silo in range(curves.shape[1]):
                right.plot(rounds, curves[:, silo], color=colours(silo % 20), alpha=0.7, linewidth=1,
                           label=f"silo {silo}")
            right.plot(rounds, np.nanmean(curves, axis=1), color="black", linewidth=2, label="mean over silos")
            right.set_xlabel("round")
            integer_axis(right.xaxis)
            right.set_ylabel("fleet model RMSE on each silo's validation frames")
            right.set_title("fleet model during training, silo by silo", fontsize=9)
            right.grid(alpha=0.3)
            legend_outside(right, fontsize=6, ncol=2 if curves.shape[1] > 12 else 1)
        else:
            right.set_visible(False)
        fig.suptitle(f"Per-silo view: {title}", fontsize=9)
        fig.tight_layout()
        written.append(save_figure(fig, run_dir.plots / "per_silo", plot_format))
        plt.close(fig)
    return written


def plot_cycle_time(plt: Any, path: Path, cycles: list[tuple[int, float]], silo_rows: dict[int, list[dict]],
                    summary: dict[str, Any], title: str, plot_format: str = "png") -> Path:
    """Each round's silo cycle as a stack of its parts (mean over silos; runtime/cycle.py,
    docs/CYCLE_TIME.md), with the measured run cycle and the delay model's beside it."""
    from fedcdl.runtime.cycle import LABELS, PARTS, per_round

    fig, ax = plt.subplots(figsize=(7, 3.8))
    rounds = per_round(silo_rows)
    ks = sorted(rounds)
    bottom = np.zeros(len(ks))
    colours = {"compute": "tab:blue", "encode_publish": "tab:orange", "transfer_receive": "tab:red",
               "waiting": "tab:grey", "mixing": "tab:green", "other": "tab:purple"}
    for part in PARTS:
        heights = np.asarray([max(rounds[k].get(part, 0.0), 0.0) for k in ks])
        if ks and heights.any():
            ax.bar(ks, heights, bottom=bottom, width=0.8, color=colours[part], label=LABELS[part])
            bottom += heights
    if cycles:
        ax.plot([c[0] for c in cycles], [c[1] for c in cycles], color="black", marker=".",
                label="run cycle: last silo done, round k-1 to k")
    if summary.get("cycle_time_ms_simulated"):
        ax.axhline(summary["cycle_time_ms_simulated"], color="grey", linestyle="--",
                   label="simulated: delay model, measured compute and message size")
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("round")
    ax.set_ylabel("ms per round (mean over silos)")
    ax.set_title(title, fontsize=9, wrap=True)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(alpha=0.3, axis="y")
    from fedcdl.runtime.plots import save_figure

    saved = save_figure(fig, path, plot_format)
    plt.close(fig)
    return saved
