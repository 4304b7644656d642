"""`fedcdl run`: train one configuration and write its run directory."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from fedcdl.cli.common import (RoundProgress, console, given_settings, one_line_errors, print_summary, run_settings,
                        setting_help)


def run(
    mode: Optional[str] = typer.Option(None, help=setting_help("mode", "cll | sfl | dfl")),
    algo: Optional[str] = typer.Option(None, help=setting_help(
        "algo", "local objective: plain | fedprox | cdl | moon | scaffold (sfl) | tracking (dfl)")),
    model: Optional[str] = typer.Option(None, help=setting_help("model", "backbone: dronet | fadnet | ...")),
    topology: Optional[str] = typer.Option(None, help=setting_help("topology", "underlay: gaia, amazon_us (nws), "
                                                                               "exodus, ..., a .gml path, or random:N[:SEED]")),
    overlay: Optional[str] = typer.Option(None, help=setting_help("overlay", "DFL overlay: ring | mst | mbst | "
                                                                             "matcha | matcha_plus | complete")),
    rounds: Optional[int] = typer.Option(None, min=1, help=setting_help("rounds", "communication rounds")),
    local_steps: Optional[int] = typer.Option(None, min=1, help=setting_help("local_steps", "u: local steps a round")),
    seed: Optional[int] = typer.Option(None, min=0, help=setting_help("seed", "seed of init and sampling")),
    bus: Optional[str] = typer.Option(None, help=setting_help("bus", "zenoh (one OS process per silo) | memory")),
    data: Optional[Path] = typer.Option(None, help="dataset cache (fedcdl data ...) [default: the built-in "
                                                   "synthetic set for the topology]"),
    batch_size: Optional[int] = typer.Option(None, min=1, help=setting_help("batch_size", "batch size")),
    lr: Optional[float] = typer.Option(None, help=setting_help("lr", "Adam learning rate")),
    beta: Optional[float] = typer.Option(None, help=setting_help("beta", "CDL weight beta in [0, 1]")),
    beta_schedule: Optional[str] = typer.Option(None, help=setting_help("beta_schedule", "constant | linear | exp")),
    mu: Optional[float] = typer.Option(None, help=setting_help("mu", "FedProx proximal mu")),
    eval_every: Optional[int] = typer.Option(None, min=1, help=setting_help("eval_every", "evaluate every N rounds")),
    eval_frames: Optional[int] = typer.Option(None, min=0, help=setting_help(
        "eval_frames", "test frames every curve point is scored on (0: all; the last round also scores all)")),
    deadline: Optional[float] = typer.Option(None, help=setting_help("deadline", "longest wait for a round's "
                                                                                 "messages, s")),
    codec: Optional[str] = typer.Option(None, help=setting_help("codec", "SFL updates: raw | stc (STAR)")),
    zenoh_mode: Optional[str] = typer.Option(None, help=setting_help("zenoh_mode", "peer | client (via --router)")),
    router: Optional[list[str]] = typer.Option(None, help="router endpoint(s) for client mode, e.g. "
                                                          "tcp/127.0.0.1:7447 (repeatable)"),
    emulate_wan: Optional[bool] = typer.Option(None, "--emulate-wan/--no-emulate-wan", help=setting_help(
        "emulate_wan", "hold every message until its delay-model arrival time")),
    matcha_budget: Optional[float] = typer.Option(None, help=setting_help("matcha_budget", "MATCHA budget")),
    checkpoint_every: Optional[int] = typer.Option(None, min=0, help=setting_help(
        "checkpoint_every", "silos checkpoint every K rounds (0: never)")),
    precision: Optional[str] = typer.Option(None, help=setting_help(
        "precision", "fp32 | bf16: forward pass in bf16 autocast (weights, loss, Adam, wire stay fp32)")),
    memory_format: Optional[str] = typer.Option(None, help=setting_help(
        "memory_format", "channels_last | contiguous layout of conv models and batches")),
    input_norm: Optional[str] = typer.Option(None, help=setting_help(
        "input_norm", "unit: x/255 | reference: ReLU((x/255-0.5)/0.5)")),
    conv_init: Optional[str] = typer.Option(None, help=setting_help(
        "conv_init", "default: PyTorch's U(+-1/sqrt(fan_in)) | kaiming: He-normal")),
    head_init: Optional[str] = typer.Option(None, help=setting_help("head_init", "default: nn.Linear's own | zero")),
    conv_padding: Optional[str] = typer.Option(None, help=setting_help(
        "conv_padding", "symmetric | same (TensorFlow 'same')")),
    label_step: Optional[float] = typer.Option(None, help=setting_help(
        "label_step", "round training labels to multiples of this; 0: off")),
    # CDL's readings and MOON (docs/METHODS.md)
    cdl_on: Optional[str] = typer.Option(None, help=setting_help(
        "cdl_on", "CDL: where H applies: output | features (before the head) | projection (fixed random)")),
    cdl_divergence: Optional[str] = typer.Option(None, help=setting_help(
        "cdl_divergence", "CDL: H is bernoulli (KL of sigmoids) | gaussian (/2 sigma^2) | softmax (features)")),
    cdl_temperature: Optional[float] = typer.Option(None, help=setting_help(
        "cdl_temperature", "CDL softmax: temperature T (the term is T^2-scaled)")),
    cdl_projection_dim: Optional[int] = typer.Option(None, min=1, help=setting_help(
        "cdl_projection_dim", "CDL projection: its width")),
    cdl_weight: Optional[str] = typer.Option(None, help=setting_help(
        "cdl_weight", "CDL: the backbone term's weight: beta (Eq. 3) | one (Eq. 10)")),
    cdl_lambda: Optional[float] = typer.Option(None, help=setting_help(
        "cdl_lambda", "CDL: overall weight of both CDL terms")),
    cdl_sub: Optional[str] = typer.Option(None, help=setting_help(
        "cdl_sub", "CDL sub-network: distilled (Eq. 11) | expert (L_lr + L_cd-) | snapshot (pre-mix copy)")),
    cdl_sub_init: Optional[str] = typer.Option(None, help=setting_help(
        "cdl_sub_init", "CDL sub-network start: after_round0 (backbone after round 0) | init (untrained)")),
    cdl_target_mode: Optional[str] = typer.Option(None, help=setting_help(
        "cdl_target_mode", "CDL: the detached target in train | eval mode (no dropout)")),
    moon_mu: Optional[float] = typer.Option(None, help=setting_help("moon_mu", "MOON: weight mu of l_con")),
    moon_tau: Optional[float] = typer.Option(None, help=setting_help("moon_tau", "MOON: temperature tau")),
    set_: Optional[list[str]] = typer.Option(None, "--set", help="any setting, KEY=VALUE (e.g. "
                                                                 "train.weight_decay=0, bus.mac=blake3); repeatable"),
    config: Optional[Path] = typer.Option(None, help="start from this config.toml: its values are kept, only the "
                                                     "flags given here change them"),
    image_size: Optional[int] = typer.Option(None, min=16, help="frame size of the default synthetic set "
                                                                "[default: 200]"),
    out: Optional[Path] = typer.Option(None, help="run directory [default: runs/<run id>]"),
    force: bool = typer.Option(False, help="--out holds a run: move it aside (named) instead of refusing"),
    resume: Optional[Path] = typer.Option(None, help="continue the stopped Zenoh run in this run directory"),
    log: str = typer.Option("none", "--log", help="also write the records as: none | tensorboard (RUN_DIR/"
                                                  "tensorboard/, needs the tensorboard extra)"),
) -> None:
    """Train one configuration and write its run directory."""
    flags = {k: v for k, v in locals().items()
             if k not in ("set_", "config", "image_size", "out", "force", "resume", "log")}
    with one_line_errors():
        from fedcdl.runtime.tracking import require

        require(log)  # before anything is generated or created
        if resume is not None:
            raise typer.Exit(_resume(resume, log))
        settings = run_settings(config, given_settings(flags, set_), image_size=image_size)
        raise typer.Exit(execute_and_report(settings, out, force, log))


def execute_and_report(settings, out: Path | None, force: bool = False, log: str = "none") -> int:
    """Run ``settings`` with a progress bar and print the results table; the exit status.
    ``log``: a tracker (runtime/tracking.py) written from the run directory once the run ends."""
    from fedcdl.launch.runner import claim_run_dir, execute

    layout = claim_run_dir(out or Path("runs") / settings.run_id, force, say=console.print)
    where = "" if settings.mode == "cll" or settings.bus.kind == "memory" else \
        f" over Zenoh ({settings.silos + 1} processes)"
    label = f"{settings.mode.upper()} {settings.algo} {settings.topology}{where}"
    with RoundProgress(settings.rounds, label) as progress:
        code, summary = execute(settings, layout, progress, say=console.print)
    if summary:
        print_summary(summary, layout.root)
        _track(log, layout)
    return code


def _track(log: str, layout) -> None:
    from fedcdl.runtime.tracking import track

    written = track(log, layout)
    if written is not None:
        console.print(f"{log}: {written}")


def _resume(path: Path, log: str = "none") -> int:
    from fedcdl.launch.runner import resume
    from fedcdl.runtime.rundir import RunDir

    layout = RunDir(path)
    code, summary = resume(layout, say=console.print)
    if summary:
        print_summary(summary, layout.root)
        _track(log, layout)
    return code
