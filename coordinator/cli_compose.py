"""`fedcdl prepare` and `fedcdl compose`: container (and several-host) runs of a topology.

- ``fedcdl prepare ... --router ENDPOINT --out RUN_DIR`` writes what every process of a
  client-mode Zenoh run reads (config.toml, the 0600 secret; the built-in synthetic set
  when no ``--data``), with the semantics of ``fedcdl run``'s launcher minus port picking.
  It is the compose file's ``init`` service, and the first step on several hosts.
- ``fedcdl compose --topology T --overlay O --out FILE`` writes a docker-compose file
  (coordinator/compose.py).
- ``fedcdl compose --run-local FILE`` runs that file's services as local processes where
  no Docker engine is: ``fedcdl router`` on a free loopback port stands in for zenohd,
  ``/runs`` and ``/data`` become local folders, and the services start in ``depends_on``
  order with their conditions (healthy, completed successfully) checked locally.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import typer

from coordinator import cli_options as opts
from coordinator import compose as compose_spec

DEFAULT_RUN_LOCAL_TIMEOUT_S = 3600.0
HEALTH_POLL_S = 0.2


def _fail(message: str, code: int = 2) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


# ------------------------------------------------------------------------------ prepare
def clear_run_outputs(root: Path) -> None:
    """Remove what a previous run left in ``root`` (only the run directory's own entries)."""
    from runtime.rundir import RunDir

    layout = RunDir(root)
    for folder in (layout.records, layout.root / "backbones", layout.root / "checkpoints", layout.plots, layout.logs):
        if folder.is_dir():
            shutil.rmtree(folder)
    for path in (layout.summary, layout.pids, layout.config, layout.secret):
        path.unlink(missing_ok=True)


def prepare(
    mode: str = typer.Option("dfl", help="sfl | dfl"),
    algo: str = opts.ALGO,
    model: str = opts.MODEL,
    topology: str = opts.TOPOLOGY,
    overlay: str = opts.OVERLAY,
    rounds: int = opts.ROUNDS,
    local_steps: int = opts.LOCAL_STEPS,
    seed: int = opts.SEED,
    data: Optional[Path] = typer.Option(None, help="dataset cache; default: the built-in synthetic set, "
                                                   "generated into $FEDCDL_CACHE"),
    out: Path = typer.Option(..., "--out", help="the run directory to write"),
    router: list[str] = typer.Option(..., "--router", help="router endpoint the processes connect to, "
                                                           "e.g. tcp/router:7447 (repeatable)"),
    image_size: int = opts.IMAGE_SIZE,
    batch_size: int = opts.BATCH_SIZE,
    deadline: float = opts.DEADLINE,
    run_id: Optional[str] = typer.Option(None, help="run id (key expressions); default: mode-algo-...-time"),
    overwrite: bool = typer.Option(False, help="replace a run directory prepared before (its outputs go)"),
) -> None:
    """Write config.toml and the secret of a client-mode Zenoh run; its processes start later."""
    from coordinator.launcher import prepare as write_run_files
    from runtime.rundir import RunDir
    from coordinator.runner import RunRequest, build_config

    if mode == "cll":
        _fail("--mode cll is one process: use `fedcdl run --mode cll`")
    layout = RunDir(out)
    if layout.config.exists() and not overwrite:
        _fail(f"{out}: already holds a run (config.toml); pass --overwrite to replace it")
    request = RunRequest(mode=mode, algo=algo, model=model, topology=topology, overlay=overlay, rounds=rounds,
                         local_steps=local_steps, seed=seed, bus="zenoh", out=out, data=data,
                         batch_size=batch_size, deadline=deadline, zenoh_mode="client", routers=tuple(router),
                         image_size=image_size)
    try:
        config = build_config(request)
        if run_id is not None:
            config = config.replace(run_id=run_id).validate()
        if overwrite:
            clear_run_outputs(layout.root)
        config = write_run_files(layout, config)
    except (ValueError, FileNotFoundError, PermissionError) as err:
        _fail(str(err))
    typer.echo(f"prepared run {config.run_id} in {layout.root}: {config.mode.upper()} {config.algo} on "
               f"{config.topology}, {config.silos} silos, routers {', '.join(config.bus.routers)}, data {config.data}")
    typer.echo(f"start: fedcdl coordinator --run-dir {layout.root}; "
               f"fedcdl silo --run-dir {layout.root} --id I (I = 0..{config.silos - 1})")


# ------------------------------------------------------------------------------ compose
def compose(
    topology: Optional[str] = typer.Option(None, help="underlay network: gaia, amazon_us (nws), exodus, ..."),
    overlay: str = typer.Option("ring", help="DFL overlay: ring | mst | mbst | matcha | matcha_plus | complete"),
    mode: str = typer.Option("dfl", help="sfl | dfl"),
    algo: str = typer.Option("cdl", help="plain | fedprox | cdl"),
    model: str = typer.Option("dronet"),
    rounds: Optional[int] = typer.Option(None, min=1, help="rounds (default 10); with --run-local: override"),
    seed: int = typer.Option(0, min=0),
    local_steps: int = typer.Option(1, min=1),
    batch_size: Optional[int] = typer.Option(None, min=1, help="batch size (default 32); with --run-local: override"),
    image_size: Optional[int] = typer.Option(None, min=1, help="synthetic image size (default 200); "
                                                               "with --run-local: override"),
    deadline: Optional[float] = typer.Option(None, help="longest wait for a round's messages, s (default 120); "
                                                        "with --run-local: override"),
    data: Optional[Path] = typer.Option(None, help="host dataset cache, mounted read-only at /data "
                                                   "(default: synthesize into the data volume); "
                                                   "with --run-local: a local cache to use instead"),
    image: str = typer.Option(compose_spec.FEDCDL_IMAGE, help="fedcdl image name"),
    router_image: str = typer.Option(compose_spec.ROUTER_IMAGE, help="Zenoh router image"),
    out: Optional[Path] = typer.Option(None, help="compose file to write (default: standard output)"),
    run_local: Optional[Path] = typer.Option(None, help="run this compose file's services as local processes"),
    workdir: Optional[Path] = typer.Option(None, help="--run-local: folder for the volumes (default: a new temp dir)"),
    timeout: float = typer.Option(DEFAULT_RUN_LOCAL_TIMEOUT_S, help="--run-local: stop everything after this, s"),
) -> None:
    """Write a docker-compose file for a topology, or (--run-local) run one without Docker."""
    if run_local is not None:
        if topology is not None or out is not None:
            _fail("--run-local FILE runs an existing file: --topology/--out generate one")
        overrides = RunOverrides(rounds=rounds, batch_size=batch_size, image_size=image_size,
                                 data=str(data.resolve()) if data is not None else None, deadline_s=deadline)
        try:
            code = run_compose_locally(run_local, overrides, workdir, timeout)
        except (ValueError, FileNotFoundError) as err:
            _fail(str(err))
        raise typer.Exit(code)
    if topology is None:
        _fail("give --topology NETWORK (or --run-local FILE)")
    spec = compose_spec.ComposeSpec(
        topology=topology, overlay=overlay, mode=mode, algo=algo, model=model,
        rounds=rounds if rounds is not None else 10, seed=seed, local_steps=local_steps,
        batch_size=batch_size if batch_size is not None else 32,
        image_size=image_size if image_size is not None else 200,
        deadline_s=deadline if deadline is not None else 120.0,
        data=str(data.resolve()) if data is not None else None, image=image, router_image=router_image)
    try:
        text = compose_spec.render(spec)
    except (ValueError, KeyError) as err:
        _fail(str(err))
    if out is None:
        typer.echo(text, nl=False)
        return
    from runtime.storage import atomic_write_text

    atomic_write_text(out, text)
    services = len(compose_spec.parse_yaml(text)["services"])
    typer.echo(f"wrote {out}: {services} services ({spec.run_id})", err=True)


# ------------------------------------------------------------------------------ run-local
@dataclass(frozen=True)
class RunOverrides:
    """`fedcdl prepare` options --run-local replaces in the file's init command (None: keep)."""

    rounds: int | None = None
    batch_size: int | None = None
    image_size: int | None = None
    data: str | None = None
    deadline_s: float | None = None

    def apply(self, argv: list[str]) -> list[str]:
        argv = list(argv)
        for option, value in (("--rounds", self.rounds), ("--batch-size", self.batch_size),
                              ("--image-size", self.image_size), ("--data", self.data),
                              ("--deadline", self.deadline_s)):
            if value is not None:
                argv = set_option(argv, option, str(value))
        return argv


def set_option(argv: list[str], option: str, value: str) -> list[str]:
    """``argv`` with ``option value`` replaced (both ``--opt v`` and ``--opt=v``), or appended."""
    out, i, done = [], 0, False
    while i < len(argv):
        word = argv[i]
        if word == option and i + 1 < len(argv):
            out += [option, value]
            i += 2
            done = True
            continue
        if word.startswith(option + "="):
            out.append(f"{option}={value}")
            done = True
        else:
            out.append(word)
        i += 1
    return out if done else out + [option, value]


def option_value(argv: list[str], option: str) -> str | None:
    for i, word in enumerate(argv):
        if word == option and i + 1 < len(argv):
            return argv[i + 1]
        if word.startswith(option + "="):
            return word.split("=", 1)[1]
    return None


@dataclass
class LocalService:
    """One compose service as a local process."""

    name: str
    argv: list[str]
    env: dict[str, str]
    depends: dict[str, str]                 # service -> condition
    health: list[str] | None = None         # a local command that exits 0 when healthy
    router_port: int | None = None          # set for Zenoh router services (health: the port accepts)
    prepares: bool = False                  # runs `fedcdl prepare` (writes the run directory)
    log: Path | None = None


def is_router_service(service: dict[str, Any]) -> bool:
    image = str(service.get("image", ""))
    return image.split(":", 1)[0].endswith("eclipse/zenoh") or "zenohd" in str(service.get("entrypoint", ""))


def _as_argv(value: Any) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        return shlex.split(value)
    return [str(word) for word in value]


def _as_env(value: Any) -> dict[str, str]:
    if value is None:
        return {}
    if isinstance(value, dict):
        return {str(k): "" if v is None else str(v).lower() if isinstance(v, bool) else str(v)
                for k, v in value.items()}
    env = {}
    for item in value:
        key, _, val = str(item).partition("=")
        env[key] = val
    return env


class PathRewriter:
    """Container paths (mount targets) and router endpoints -> their local stand-ins."""

    def __init__(self, mounts: dict[str, Path], endpoints: dict[str, str]) -> None:
        self.endpoints = endpoints
        targets = sorted(mounts, key=len, reverse=True)
        self.mounts = mounts
        self._pattern = re.compile(r"(?<![\w./-])(" + "|".join(re.escape(t) for t in targets) + r")(?=$|[/\s'\":;,])") \
            if targets else None

    def __call__(self, text: str) -> str:
        for container, local in self.endpoints.items():
            text = text.replace(container, local)
        if self._pattern is not None:
            text = self._pattern.sub(lambda m: str(self.mounts[m.group(1)]), text)
        return text


def _mounts(service: dict[str, Any], compose_dir: Path, workdir: Path) -> dict[str, Path]:
    mounts: dict[str, Path] = {}
    for entry in service.get("volumes") or []:
        if isinstance(entry, dict):  # long syntax
            source, target = str(entry.get("source", "")), str(entry["target"])
        else:
            parts = str(entry).split(":")
            source, target = (parts[0], parts[1]) if len(parts) >= 2 else ("", parts[0])
        if source.startswith(("/", ".", "~")):
            local = (compose_dir / Path(source).expanduser()).resolve()
        else:
            local = workdir / (source or target.strip("/").replace("/", "_"))
            local.mkdir(parents=True, exist_ok=True)
        mounts[target.rstrip("/") or "/"] = local
    return mounts


def free_port() -> int:
    from proto.zenoh_bus import free_tcp_port

    return free_tcp_port()


def plan_local(document: dict[str, Any], compose_dir: Path, workdir: Path,
               overrides: RunOverrides = RunOverrides()) -> list[LocalService]:
    """The local processes of a compose document, in file order, with their rewritten argv/env."""
    services: dict[str, Any] = document["services"]
    problems = compose_spec.validate_compose(document)
    if problems:
        raise ValueError("compose file: " + "; ".join(problems))
    ports = {name: free_port() for name, svc in services.items() if is_router_service(svc)}
    if not ports:
        raise ValueError("compose file: no Zenoh router service (image eclipse/zenoh)")
    endpoints: dict[str, str] = {}
    for name, port in ports.items():
        command = _as_argv(services[name].get("command"))
        container_ports = {int(m.group(1)) for m in re.finditer(r"tcp/[^:\s]+:(\d+)", " ".join(command))}
        for container_port in container_ports or {compose_spec.ROUTER_PORT}:
            endpoints[f"tcp/{name}:{container_port}"] = f"tcp/127.0.0.1:{port}"
    python = [sys.executable, "-m", "coordinator.cli"]
    plan = []
    for name, service in services.items():
        depends = {dep: (cond or {}).get("condition", "service_started") if isinstance(cond, dict) else
                   "service_started" for dep, cond in _depends(service).items()}
        rewrite = PathRewriter(_mounts(service, compose_dir, workdir), endpoints)
        env = {key: rewrite(value) for key, value in _as_env(service.get("environment")).items()}
        if name in ports:
            command = _as_argv(service.get("command"))
            connects = [endpoints.get(e, e) for flag, e in zip(command, command[1:]) if flag in ("-e", "--connect")]
            argv = python + ["router", "--listen", f"tcp/127.0.0.1:{ports[name]}"]
            for endpoint in connects:
                argv += ["--connect", endpoint]
            plan.append(LocalService(name, argv, env, depends, router_port=ports[name]))
            continue
        entrypoint = _as_argv(service.get("entrypoint"))
        command = [rewrite(word) for word in _as_argv(service.get("command"))]
        if command and command[0] == "prepare":
            command = overrides.apply(command)
        if entrypoint and entrypoint[0] != "fedcdl":
            argv = [rewrite(word) for word in entrypoint] + command
        else:
            argv = python + [rewrite(word) for word in entrypoint[1:]] + command
        health = None
        test = (service.get("healthcheck") or {}).get("test")
        if isinstance(test, list) and test and test[0] in ("CMD", "CMD-SHELL"):
            health = [rewrite(word) for word in test[1:]] if test[0] == "CMD" else ["sh", "-c", rewrite(" ".join(test[1:]))]
        plan.append(LocalService(name, argv, env, depends, health=health, prepares=command[:1] == ["prepare"]))
    return plan


def _depends(service: dict[str, Any]) -> dict[str, Any]:
    depends = service.get("depends_on") or {}
    if isinstance(depends, list):  # short syntax
        return {name: {"condition": "service_started"} for name in depends}
    return depends


def _port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.settimeout(0.2)
        return sock.connect_ex(("127.0.0.1", port)) == 0


@dataclass
class _State:
    healthy: set[str] = field(default_factory=set)
    last_probe: dict[str, float] = field(default_factory=dict)


def run_compose_locally(path: Path, overrides: RunOverrides = RunOverrides(), workdir: Path | None = None,
                        timeout_s: float = DEFAULT_RUN_LOCAL_TIMEOUT_S) -> int:
    """Start the services of compose file ``path`` as local processes; 0 once all but the routers exit 0."""
    from coordinator.launcher import Children
    from runtime.storage import atomic_write_json

    document = compose_spec.load_compose(path)
    workdir = Path(workdir).resolve() if workdir is not None else Path(tempfile.mkdtemp(prefix="fedcdl-compose-"))
    workdir.mkdir(parents=True, exist_ok=True)
    plan = plan_local(document, Path(path).resolve().parent, workdir, overrides)
    by_name = {service.name: service for service in plan}
    run_dir = None
    for service in plan:
        if service.prepares:
            out = option_value(service.argv, "--out")
            run_dir = Path(out) if out is not None else None
    base_env = dict(os.environ, PYTHONUNBUFFERED="1")
    for service in plan:
        in_run_dir = run_dir is not None and service.router_port is None and not service.prepares
        service.log = (run_dir / "logs" if in_run_dir else workdir / "logs") / f"{service.name}.log"
    typer.echo(f"run-local {path}: {len(plan)} services, volumes under {workdir}", err=True)

    children = Children()
    state = _State()
    interrupted: list[int] = []
    previous = {s: signal.signal(s, lambda signum, _frame: interrupted.append(signum))
                for s in (signal.SIGINT, signal.SIGTERM)}
    end = time.monotonic() + timeout_s
    code = 0
    try:
        while True:
            if interrupted:
                typer.echo(f"signal {interrupted[0]}: stopping the processes this run started", err=True)
                code = 128 + interrupted[0]
                break
            children.running()  # polls every process
            failed = children.failed()
            if failed:
                names = ", ".join(f"{name} (exit {rc}, log {by_name[name].log})" for name, rc in failed)
                typer.echo(f"run failed: {names}", err=True)
                code = 1
                break
            routers_down = [s.name for s in plan if s.router_port is not None and s.name in children.procs
                            and children.procs[s.name].poll() is not None]
            if routers_down:
                typer.echo(f"run failed: router {', '.join(routers_down)} exited", err=True)
                code = 1
                break
            if time.monotonic() > end:
                typer.echo(f"run failed: not finished after {timeout_s:.0f} s; still running: "
                           f"{', '.join(children.running())}", err=True)
                code = 124
                break
            started_now = False
            for service in plan:
                if service.name not in children.procs and _ready(service, by_name, children, state):
                    if service.log.parent == (run_dir / "logs" if run_dir else None):
                        service.log.parent.mkdir(parents=True, exist_ok=True)
                    children.start(service.name, service.argv, service.log, {**base_env, **service.env})
                    started_now = True
            if started_now and run_dir is not None and run_dir.is_dir() and (run_dir / "config.toml").exists():
                atomic_write_json(run_dir / "pids.json", {"launcher": os.getpid(), **children.pids()})
            workers = [s.name for s in plan if s.router_port is None]
            if all(name in children.procs and children.procs[name].poll() == 0 for name in workers):
                break
            time.sleep(0.1)
    finally:
        children.stop_all()
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    if code == 0 and run_dir is not None and (run_dir / "summary.json").exists():
        from coordinator.runner import print_summary

        print_summary(json.loads((run_dir / "summary.json").read_text()), run_dir)
    if run_dir is not None:
        typer.echo(f"run directory: {run_dir}")
    typer.echo(f"volumes and router/init logs: {workdir}")
    return code


def _ready(service: LocalService, by_name: dict[str, LocalService], children: Any, state: _State) -> bool:
    """Whether every ``depends_on`` condition of ``service`` holds now."""
    for dep, condition in service.depends.items():
        proc = children.procs.get(dep)
        if proc is None:
            return False
        if condition == "service_completed_successfully":
            if proc.poll() != 0:
                return False
        elif condition == "service_healthy" and not _healthy(by_name[dep], state):
            return False
    return True


def _healthy(service: LocalService, state: _State) -> bool:
    if service.name in state.healthy:
        return True
    now = time.monotonic()
    if now - state.last_probe.get(service.name, 0.0) < HEALTH_POLL_S:
        return False
    state.last_probe[service.name] = now
    if service.router_port is not None:
        ok = _port_open(service.router_port)
    elif service.health is not None:
        ok = subprocess.run(service.health, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, timeout=30).returncode == 0
    else:
        ok = True
    if ok:
        state.healthy.add(service.name)
    return ok
