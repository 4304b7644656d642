"""`fedcdl compose --run-local FILE`: a compose file's services as local processes, no Docker.

``fedcdl router`` on a free loopback port stands in for zenohd, ``/runs`` and ``/data``
become local folders, and the services start in ``depends_on`` order with their conditions
(healthy, completed successfully) checked locally. A test runs the committed file this way
and compares the backbone hashes with an in-memory run.
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fedcdl.launch import compose as compose_spec
from fedcdl.launch.launcher import FEDCDL

DEFAULT_RUN_LOCAL_TIMEOUT_S = 3600.0
HEALTH_POLL_S = 0.2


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
        if self.data is not None and self.image_size is None:
            argv = drop_option(argv, "--image-size")  # the given dataset's frames have their own size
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


def drop_option(argv: list[str], option: str) -> list[str]:
    """``argv`` without ``option`` and its value (``--opt v`` or ``--opt=v``)."""
    out, i = [], 0
    while i < len(argv):
        if argv[i] == option:
            i += 2
            continue
        if not argv[i].startswith(option + "="):
            out.append(argv[i])
        i += 1
    return out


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
    """zenohd (its image or entrypoint), or `fedcdl router` from the fedcdl image."""
    image = str(service.get("image", ""))
    if image.split(":", 1)[0].endswith("eclipse/zenoh") or "zenohd" in str(service.get("entrypoint", "")):
        return True
    entrypoint = _as_argv(service.get("entrypoint"))
    command = _as_argv(service.get("command"))
    return entrypoint in ([], ["fedcdl"]) and command[:1] == ["router"]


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
        # one pass, whole endpoints only (tcp/127.0.0.1:7447 is not a prefix of ...:74470)
        self._endpoint = re.compile("(?:" + "|".join(re.escape(e) for e in sorted(endpoints, key=len, reverse=True))
                                    + r")(?!\d)") if endpoints else None
        targets = sorted(mounts, key=len, reverse=True)
        self.mounts = mounts
        self._pattern = re.compile(r"(?<![\w./-])(" + "|".join(re.escape(t) for t in targets) + r")(?=$|[/\s'\":;,])") \
            if targets else None

    def __call__(self, text: str) -> str:
        if self._endpoint is not None:
            text = self._endpoint.sub(lambda m: self.endpoints[m.group(0)], text)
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
    from fedcdl.proto.ports import free_tcp_port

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
        listens = [(m.group(1), int(m.group(2))) for flag, word in zip(command, command[1:])
                   if flag in ("-l", "--listen") for m in [re.fullmatch(r"tcp/([^:\s]+):(\d+)", word)] if m]
        for host, container_port in listens or [("0.0.0.0", compose_spec.ROUTER_PORT)]:
            endpoints[f"tcp/{name}:{container_port}"] = f"tcp/127.0.0.1:{port}"
            if services[name].get("network_mode") == "host" or host in ("127.0.0.1", "localhost"):
                # a host-network file's clients name the router by loopback address
                endpoints[f"tcp/127.0.0.1:{container_port}"] = f"tcp/127.0.0.1:{port}"
                endpoints[f"tcp/localhost:{container_port}"] = f"tcp/127.0.0.1:{port}"
    python = list(FEDCDL)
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
                        timeout_s: float = DEFAULT_RUN_LOCAL_TIMEOUT_S,
                        say: Callable[[str], None] = print) -> tuple[int, Path | None, Path]:
    """Start the services of compose file ``path`` as local processes, until all but the
    routers exit 0; returns (exit status, run directory, workdir of the volumes and logs).

    Where forking is wanted (Linux; FEDCDL_LAUNCH) each `fedcdl` service (router, prepare,
    coordinator, silos) is forked from one warm interpreter (:mod:`launch.warm`) instead of
    exec'd; other services are always exec'd."""
    from fedcdl.launch.launcher import Children, forking_wanted, fresh_log
    from fedcdl.launch.warm import WarmFedcdl
    from fedcdl.runtime.storage import atomic_write_json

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
    say(f"run-local {path}: {len(plan)} services, volumes under {workdir}")

    children = Children()
    warm = WarmFedcdl() if forking_wanted() else None
    state = _State()
    interrupted: list[int] = []
    previous = {s: signal.signal(s, lambda signum, _frame: interrupted.append(signum))
                for s in (signal.SIGINT, signal.SIGTERM)}
    end = time.monotonic() + timeout_s
    code = 0
    try:
        while True:
            if interrupted:
                say(f"signal {interrupted[0]}: stopping the processes this run started")
                code = 128 + interrupted[0]
                break
            children.running()  # polls every process
            failed = children.failed()
            if failed:
                names = ", ".join(f"{name} (exit {rc}, log {by_name[name].log})" for name, rc in failed)
                say(f"run failed: {names}")
                code = 1
                break
            routers_down = [s.name for s in plan if s.router_port is not None and s.name in children.procs
                            and children.procs[s.name].poll() is not None]
            if routers_down:
                say(f"run failed: router {', '.join(routers_down)} exited")
                code = 1
                break
            if time.monotonic() > end:
                say(f"run failed: not finished after {timeout_s:.0f} s; still running: "
                           f"{', '.join(children.running())}")
                code = 124
                break
            started_now = False
            for service in plan:
                if service.name not in children.procs and _ready(service, by_name, children, state):
                    env = {**base_env, **service.env}
                    if warm is not None and service.argv[:len(FEDCDL)] == FEDCDL:
                        children.adopt(service.name,
                                       warm.start(service.argv[len(FEDCDL):], fresh_log(service.log), env=env))
                    else:
                        children.start(service.name, service.argv, service.log, env)
                    started_now = True
            if started_now and run_dir is not None and run_dir.is_dir() and (run_dir / "config.toml").exists():
                atomic_write_json(run_dir / "pids.json", {"launcher": os.getpid(), **children.pids()})
            workers = [s.name for s in plan if s.router_port is None]
            if all(name in children.procs and children.procs[name].poll() == 0 for name in workers):
                break
            time.sleep(0.1)
    finally:
        children.stop_all()
        if warm is not None:
            warm.close()
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    return code, run_dir, workdir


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
