"""`fedcdl run`: train one configuration and write its run directory."""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional

import typer

from fedcdl.cli.common import (RoundProgress, console, given_settings, one_line_errors, print_cycle_breakdown,
                               print_summary, registry_option, run_settings, setting_choices, setting_option,
                               with_default, with_method_flags)

# the choices of the flags that have a fixed set of names: the registries' and the settings'
Mode = setting_choices("mode")
InputNorm = setting_choices("input_norm")
ConvInit = setting_choices("conv_init")
HeadInit = setting_choices("head_init")
ConvPadding = setting_choices("conv_padding")
Bus = setting_choices("bus")
ZenohMode = setting_choices("zenoh_mode")
Precision = setting_choices("precision")
MemoryFormat = setting_choices("memory_format")
Launcher = Literal["local", "ray"]  # launch.runner.LAUNCHERS

# the panels of `fedcdl run --help`
RUN, TRAINING, METHOD, BUS, FAULTS, PERFORMANCE = "Run", "Training", "Method", "Bus", "Faults", "Performance"


def run(
    mode: Optional[Mode] = setting_option("mode", "cll: one centralised learner | sfl: server-based | dfl: "
                                         "decentralised", RUN),
    topology: Optional[str] = setting_option("topology", "underlay: gaia, amazon_us (nws), exodus, ..., a .gml path, "
                                             "or random:N[:SEED]", RUN),
    overlay: Optional[str] = registry_option("overlay", "DFL overlay", RUN),
    rounds: Optional[int] = setting_option("rounds", "communication rounds", RUN, min=1),
    seed: Optional[int] = setting_option("seed", "seed of init and sampling", RUN, min=0),
    data: Optional[Path] = typer.Option(None, help=with_default("dataset cache (fedcdl data ...)", "the built-in "
                                        "synthetic set for the topology"), rich_help_panel=RUN),
    image_size: Optional[int] = typer.Option(None, min=16, help=with_default(
        "frame size, px: of the default synthetic set, or the one --data must hold", "200, or the cache's"),
        rich_help_panel=RUN),
    eval_every: Optional[int] = setting_option("eval_every", "evaluate every N rounds", RUN, min=1),
    eval_frames: Optional[int] = setting_option(
        "eval_frames", "test frames every curve point is scored on (0: all; the last round also scores all)", RUN,
        min=0),
    set_: Optional[list[str]] = typer.Option(None, "--set", help=with_default(
        "any setting, KEY=VALUE (e.g. train.weight_decay=0, bus.mac=blake3); repeatable", "none"),
        rich_help_panel=RUN),
    config: Optional[Path] = typer.Option(None, help=with_default(
        "start from this config.toml: its values are kept, only the flags given here change them",
        "the defaults shown here"), rich_help_panel=RUN),
    out: Optional[Path] = typer.Option(None, help=with_default("run directory", "runs/<run id>"),
                                       rich_help_panel=RUN),
    force: bool = typer.Option(False, help="--out holds a run: move it aside (named) instead of refusing",
                               rich_help_panel=RUN),
    resume: Optional[Path] = typer.Option(None, help=with_default(
        "continue the stopped Zenoh run in this run directory", "a new run"), rich_help_panel=RUN),
    log: Literal["none", "tensorboard"] = typer.Option("none", "--log", help="also write the records for a tracker: "
                                "tensorboard (RUN_DIR/tensorboard/, needs the tensorboard extra)", rich_help_panel=RUN),
    # training
    model: Optional[str] = registry_option("model", "backbone", TRAINING),
    local_steps: Optional[int] = setting_option("local_steps", "u: local steps a round", TRAINING, min=1),
    batch_size: Optional[int] = setting_option("batch_size", "batch size", TRAINING, min=1),
    lr: Optional[float] = setting_option("lr", "learning rate", TRAINING),
    input_norm: Optional[InputNorm] = setting_option("input_norm", "unit: x/255 | reference: ReLU((x/255-0.5)/0.5)",
                                               TRAINING),
    conv_init: Optional[ConvInit] = setting_option("conv_init", "default: PyTorch's U(+-1/sqrt(fan_in)) | kaiming: "
                                              "He-normal", TRAINING),
    head_init: Optional[HeadInit] = setting_option("head_init", "zero: the untrained model predicts 0 | default: "
                                              "nn.Linear's own", TRAINING),
    conv_padding: Optional[ConvPadding] = setting_option("conv_padding", "symmetric | same (TensorFlow 'same')", TRAINING),
    label_step: Optional[float] = setting_option("label_step", "round training labels to multiples of this; 0: off",
                                                 TRAINING),
    # method (docs/METHODS.md)
    algo: Optional[str] = registry_option("algo", "method (docs/METHODS.md; each one's own flags follow)", METHOD),
    codec: Optional[str] = registry_option("codec", "SFL updates: raw | stc (STAR)", METHOD),
    matcha_budget: Optional[float] = setting_option("matcha_budget", "MATCHA budget", METHOD),
    # bus
    bus: Optional[Bus] = setting_option("bus", "zenoh: one OS process per silo | memory: one process, in lockstep",
                                        BUS),
    zenoh_mode: Optional[ZenohMode] = setting_option("zenoh_mode", "peer | client (via --router)", BUS),
    launcher: Launcher = typer.Option("local", help="who starts the processes: local: this machine | ray: a Ray "
                                      "cluster, over Zenoh (needs the ray extra)", rich_help_panel=BUS),
    ray_address: Optional[str] = typer.Option(None, help=with_default(
        "--launcher ray: the cluster, e.g. auto or HOST:6379", "RAY_ADDRESS, else a new local Ray"),
        rich_help_panel=BUS),
    router: Optional[list[str]] = setting_option("router", "router endpoint(s) for client mode, e.g. "
                                                 "tcp/127.0.0.1:7447 (repeatable)", BUS),
    # faults
    deadline: Optional[float] = setting_option("deadline", "longest wait for a round's messages, s", FAULTS),
    checkpoint_every: Optional[int] = setting_option("checkpoint_every", "silos checkpoint every K rounds (0: never)",
                                                     FAULTS, min=0),
    emulate_wan: Optional[bool] = setting_option("emulate_wan", "hold every message until its delay-model arrival "
                                                 "time", FAULTS, "--emulate-wan/--no-emulate-wan"),
    # performance
    precision: Optional[Precision] = setting_option(
        "precision", "fp32 | bf16: forward pass in bf16 autocast (weights, loss, Adam, wire stay fp32)", PERFORMANCE),
    memory_format: Optional[MemoryFormat] = setting_option(
        "memory_format", "layout of conv models and batches", PERFORMANCE),
    methods: Optional[dict] = None,
) -> None:
    """Train one configuration and write its run directory."""
    flags = {k: v for k, v in locals().items()
             if k not in ("set_", "config", "image_size", "out", "force", "resume", "log", "methods", "launcher",
                          "ray_address")}
    with one_line_errors():
        from fedcdl.runtime.tracking import require

        require(log)  # before anything is generated or created
        if launcher == "ray" and bus == "memory":
            raise ValueError("--launcher ray runs one process per silo over Zenoh: drop --bus memory")
        if resume is not None:
            raise typer.Exit(_resume(resume, log, launcher, ray_address))
        settings = run_settings(config, {**(methods or {}), **given_settings(flags, set_)}, image_size=image_size)
        raise typer.Exit(execute_and_report(settings, out, force, log, launcher, ray_address))



run = with_method_flags(run, METHOD)  # each method's own flags, from its settings (learn/method.py)

def execute_and_report(settings, out: Path | None, force: bool = False, log: str = "none", launcher: str = "local",
                       ray_address: str | None = None) -> int:
    """Run ``settings`` with a progress bar and print the results table; the exit status.
    ``log``: a tracker (runtime/tracking.py) written from the run directory once the run ends;
    ``launcher``: who starts the processes (launch.runner.LAUNCHERS)."""
    from fedcdl.launch.runner import execute, launcher_settings, new_run_dir

    settings = launcher_settings(settings, launcher)
    where = "" if settings.mode == "cll" or settings.processes == "one" else \
        f" over Zenoh ({settings.silos + 1} processes{' on Ray' if launcher == 'ray' else ''})"
    label = f"{settings.mode.upper()} {settings.algo} {settings.topology}{where}"
    with new_run_dir(out or Path("runs") / settings.run_id, force, say=console.print) as layout, \
            RoundProgress(settings.rounds, label) as progress:
        code, summary = execute(settings, layout, progress, say=console.print, launcher=launcher,
                                ray_address=ray_address)
    if summary:
        print_summary(summary, layout.root)
        print_cycle_breakdown(summary)
        _track(log, layout)
    return code


def _track(log: str, layout) -> None:
    from fedcdl.runtime.tracking import track

    written = track(log, layout)
    if written is not None:
        console.print(f"{log}: {written}")


def _resume(path: Path, log: str = "none", launcher: str = "local", ray_address: str | None = None) -> int:
    from fedcdl.launch.runner import resume
    from fedcdl.runtime.rundir import RunDir

    layout = RunDir(path)
    code, summary = resume(layout, say=console.print, launcher=launcher, ray_address=ray_address)
    if summary:
        print_summary(summary, layout.root)
        print_cycle_breakdown(summary)
        _track(log, layout)
    return code
