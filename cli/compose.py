"""`fedcdl prepare` and `fedcdl compose`: container (and several-host) runs of a topology.

- ``fedcdl prepare ... --router ENDPOINT --out RUN_DIR`` writes what every process of a
  client-mode Zenoh run reads (config.toml, the 0600 secret; the built-in synthetic set
  when no ``--data``), with the settings of ``fedcdl run`` (defaults or a --config file,
  only the flags given applied) minus port picking. It is the compose file's ``init``
  service, and the first step on several hosts.
- ``fedcdl compose --topology T [flags] --out FILE`` writes a docker-compose file
  (launch/compose.py); ``fedcdl compose --run-local FILE`` runs one as local processes
  (launch/compose_local.py).
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path
from typing import Optional

import typer

from fedcdl.cli.common import console, errors, fail, given_settings, one_line_errors, print_summary, run_settings, setting_help
from fedcdl.learn.method import names_line


def clear_run_outputs(root: Path) -> None:
    """Remove what a previous run left in ``root`` (only the run directory's own entries)."""
    from fedcdl.runtime.rundir import RunDir

    layout = RunDir(root)
    for folder in (layout.records, layout.root / "backbones", layout.root / "checkpoints", layout.plots, layout.logs):
        if folder.is_dir():
            shutil.rmtree(folder)
    for path in (layout.summary, layout.pids, layout.config, layout.secret):
        path.unlink(missing_ok=True)


def prepare(
    mode: Optional[str] = typer.Option(None, help=setting_help("mode", "sfl | dfl")),
    algo: Optional[str] = typer.Option(None, help=setting_help("algo", f"method: {names_line()}")),
    model: Optional[str] = typer.Option(None, help=setting_help("model", "backbone")),
    topology: Optional[str] = typer.Option(None, help=setting_help("topology", "underlay network")),
    overlay: Optional[str] = typer.Option(None, help=setting_help("overlay", "DFL overlay")),
    rounds: Optional[int] = typer.Option(None, min=1, help=setting_help("rounds", "communication rounds")),
    local_steps: Optional[int] = typer.Option(None, min=1, help=setting_help("local_steps", "u")),
    seed: Optional[int] = typer.Option(None, min=0, help=setting_help("seed", "seed")),
    batch_size: Optional[int] = typer.Option(None, min=1, help=setting_help("batch_size", "batch size")),
    deadline: Optional[float] = typer.Option(None, help=setting_help("deadline", "longest wait for a round, s")),
    data: Optional[Path] = typer.Option(None, help="dataset cache [default: the built-in synthetic set, "
                                                   "generated into $FEDCDL_CACHE]"),
    set_: Optional[list[str]] = typer.Option(None, "--set", help="any setting, KEY=VALUE; repeatable [default: none]"),
    config: Optional[Path] = typer.Option(None, help="start from this config.toml; flags given change it [default: the defaults]"),
    out: Path = typer.Option(..., "--out", help="the run directory to write"),
    router: list[str] = typer.Option(..., "--router", help="router endpoint the processes connect to, "
                                                           "e.g. tcp/router:7447 (repeatable)"),
    image_size: Optional[int] = typer.Option(None, min=16, help="default synthetic set's frame size [default: 200]"),
    run_id: Optional[str] = typer.Option(None, help="run id (key expressions) [default: mode-algo-...-time]"),
    overwrite: bool = typer.Option(False, help="replace a run directory prepared before (its outputs go)"),
) -> None:
    """Write config.toml and the secret of a client-mode Zenoh run; its processes start later."""
    from fedcdl.launch.launcher import prepare as write_run_files
    from fedcdl.runtime.rundir import RunDir

    flags = {k: v for k, v in locals().items() if k not in ("set_", "config", "out", "router", "image_size",
                                                            "run_id", "overwrite")}
    with one_line_errors():
        given = {**given_settings(flags, set_), "bus.kind": "zenoh", "zenoh_mode": "client",
                 "routers": tuple(router)}
        settings = run_settings(config, given, image_size=image_size, run_id=run_id)
        if settings.mode == "cll":
            raise fail("--mode cll is one process: use `fedcdl run --mode cll`")
        layout = RunDir(out)
        if layout.config.exists() and not overwrite:
            raise fail(f"{out}: already holds a run (config.toml); pass --overwrite to replace it")
        if overwrite:
            clear_run_outputs(layout.root)
        settings = write_run_files(layout, settings, launched_here=False)
    typer.echo(f"prepared run {settings.run_id} in {layout.root}: {settings.mode.upper()} {settings.algo} on "
               f"{settings.topology}, {settings.silos} silos, routers {', '.join(settings.bus.routers)}, "
               f"data {settings.data}")
    typer.echo(f"start: fedcdl coordinator --run-dir {layout.root}; "
               f"fedcdl silo --run-dir {layout.root} --id I (I = 0..{settings.silos - 1})")


def compose(
    topology: Optional[str] = typer.Option(None, help="underlay network: gaia, amazon_us (nws), exodus, ... [default: none: required unless --run-local]"),
    overlay: Optional[str] = typer.Option(None, help=setting_help("overlay", "DFL overlay")),
    mode: Optional[str] = typer.Option(None, help=setting_help("mode", "sfl | dfl")),
    algo: Optional[str] = typer.Option(None, help=setting_help("algo", f"method: {names_line()}")),
    model: Optional[str] = typer.Option(None, help=setting_help("model", "backbone")),
    rounds: Optional[int] = typer.Option(None, min=1, help=setting_help("rounds", "rounds; with --run-local: "
                                                                                  "override the file's")),
    seed: Optional[int] = typer.Option(None, min=0, help=setting_help("seed", "seed")),
    local_steps: Optional[int] = typer.Option(None, min=1, help=setting_help("local_steps", "u")),
    batch_size: Optional[int] = typer.Option(None, min=1, help=setting_help("batch_size", "batch size; with "
                                                                                          "--run-local: override")),
    image_size: Optional[int] = typer.Option(None, min=16, help="synthetic frame size [default: 200]; "
                                                                "with --run-local: override"),
    deadline: Optional[float] = typer.Option(None, help=setting_help("deadline", "longest wait for a round, s; "
                                                                                 "with --run-local: override")),
    data: Optional[Path] = typer.Option(None, help="host dataset cache, mounted read-only at /data "
                                                   "[default: synthesize into the data volume]; "
                                                   "with --run-local: a local cache to use instead"),
    image: Optional[str] = typer.Option(None, help="fedcdl image name [default: fedcdl:latest]"),
    router_image: Optional[str] = typer.Option(None, help="Zenoh router image [default: eclipse/zenoh:1.6.2]"),
    router_kind: str = typer.Option("zenohd", help="router service: zenohd (its own image) or fedcdl "
                                                   "(`fedcdl router` from the fedcdl image: nothing else to pull)"),
    network: str = typer.Option("bridge", help="bridge: the project's own network (tcp/router:PORT); host: the "
                                               "host's network, every endpoint on 127.0.0.1"),
    router_port: int = typer.Option(7447, help="port the router listens on (on the host with --network host)"),
    rest_port: int = typer.Option(8000, help="zenohd's REST port, read by its healthcheck"),
    set_: Optional[list[str]] = typer.Option(None, "--set", help="any setting, KEY=VALUE (e.g. "
                                                                 "train.weight_decay=0.0); repeatable [default: none]"),
    config: Optional[Path] = typer.Option(None, help="start from this config.toml: its values are kept, only the "
                                                     "flags and --set given change them [default: the defaults]"),
    out: Optional[Path] = typer.Option(None, help="compose file to write [default: standard output]"),
    run_local: Optional[Path] = typer.Option(None, help="run this compose file's services as local processes [default: none]"),
    workdir: Optional[Path] = typer.Option(None, help="--run-local: folder for the volumes [default: a new temp dir]"),
    timeout: float = typer.Option(3600.0, help="--run-local: stop everything after this, s"),
) -> None:
    """Write a docker-compose file for a topology, or (--run-local) run one without Docker.

    The run's settings are `fedcdl run`'s: the defaults or --config FILE, with the flags and
    --set given applied; the file's init service carries each one that is not a default."""
    from fedcdl.launch import compose as compose_spec

    if run_local is not None:
        if topology is not None or out is not None or config is not None or set_:
            raise fail("--run-local FILE runs an existing file: --topology/--config/--set/--out generate one")
        raise typer.Exit(_run_local(run_local, rounds, batch_size, image_size, data, deadline, workdir, timeout))
    flags = {"overlay": overlay, "mode": mode, "algo": algo, "model": model, "rounds": rounds, "seed": seed,
             "local_steps": local_steps, "batch_size": batch_size, "deadline": deadline}
    images = {k: v for k, v in (("image", image), ("router_image", router_image)) if v is not None}
    with one_line_errors():
        if config is not None and not config.is_file():
            raise fail(f"--config {config}: no such file")
        given = given_settings(flags, set_)
        base = None
        if config is not None:
            from fedcdl.runtime.settings import RunConfig

            base = RunConfig.load(config)
        topology = topology or given.pop("topology", None) or (base.topology if base is not None else None)
        given.pop("topology", None)
        if topology is None:
            raise fail("give --topology NETWORK (or --config FILE that names one, or --run-local FILE)")
        host_data = data.resolve() if data is not None else None
        spec = compose_spec.ComposeSpec(topology=topology, settings=tuple(given.items()), image_size=image_size,
                                        data=str(host_data) if host_data is not None else None,
                                        config_file=str(config) if config is not None else None,
                                        sets=tuple(set_ or ()), router_kind=router_kind, network=network,
                                        router_port=router_port, rest_port=rest_port, **images)
        if spec.data is None and spec.config.data:   # the file's (or --set) dataset: a host folder too
            spec = dataclasses.replace(spec, data=str(Path(spec.config.data).resolve()))
        text = compose_spec.render(spec, str(out) if out is not None else None)
        if out is None:
            typer.echo(text, nl=False)
            return
        from fedcdl.runtime.storage import atomic_write_text

        atomic_write_text(out, text)
    services = len(compose_spec.parse_yaml(text)["services"])
    errors.print(f"wrote {out}: {services} services ({spec.run_id}; compose project: -p {spec.project})")


def _run_local(path: Path, rounds, batch_size, image_size, data, deadline, workdir, timeout) -> int:
    import json

    from fedcdl.launch.compose_local import RunOverrides, run_compose_locally

    overrides = RunOverrides(rounds=rounds, batch_size=batch_size, image_size=image_size,
                             data=str(data.resolve()) if data is not None else None, deadline_s=deadline)
    with one_line_errors():
        code, run_dir, volumes = run_compose_locally(path, overrides, workdir, timeout, say=errors.print)
    if code == 0 and run_dir is not None and (run_dir / "summary.json").exists():
        print_summary(json.loads((run_dir / "summary.json").read_text()), run_dir)
    if run_dir is not None:
        console.print(f"run directory: {run_dir}")
    console.print(f"volumes and router/init logs: {volumes}")
    return code
