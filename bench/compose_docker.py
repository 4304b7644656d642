"""A generated compose file run for real in Docker containers, checked against the in-memory run.

    python bench/compose_docker.py                       # Gaia ring, 11 silos, 3 rounds, 64 px
    python bench/compose_docker.py --topology random:3   # the same at 3 silos
    python bench/compose_docker.py --kill-silo 4         # `docker kill` silo-4 mid-run: ends degraded

On a machine with a Docker engine (and Compose v2 `docker compose` or v1.29 `docker-compose`):
builds the base image if it is missing (a Debian bookworm minbase made with debootstrap from
this machine's apt mirror, for `local/...` names; pulled otherwise), builds the fedcdl image
from the Dockerfile (the CPU torch wheel from pip's find-links and this machine's CA bundle,
when there are, copied into the git-ignored docker-local/), synthesizes a tiny data set,
writes the compose file with `fedcdl compose --network host --router-kind fedcdl` (every
endpoint on 127.0.0.1, a free router port, so nothing leaves the machine), runs it under
`compose -p PROJECT up -d`, waits for the coordinator's container, copies the run directory
out, checks summary.json against the same seed's in-memory run (`fedcdl run --bus memory`),
and brings the project down, checking that no container, volume or network of it is left.
Exit 0: every check held; 1: one failed (named); 3: no usable Docker engine here.

Not part of the test suite (no Docker is assumed there); the timings it prints are of the
machine it ran on.
"""

from __future__ import annotations

import argparse
import filecmp
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FEDCDL = [sys.executable, "-m", "fedcdl"]
DOCKER_ABSENT = 3
POLL_S = 1.0


class CheckFailed(Exception):
    """One check of the run did not hold (its message names which)."""


def say(text: str) -> None:
    print(f"[compose-docker {time.strftime('%H:%M:%S')}] {text}", flush=True)


def run(argv: list[str], timeout_s: float, check: bool = True, quiet: bool = False,
        **kwargs) -> subprocess.CompletedProcess:
    """One command, bounded; its output is returned (and shown on failure)."""
    if not quiet:
        say("$ " + " ".join(argv))
    try:
        done = subprocess.run(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              stdin=subprocess.DEVNULL, timeout=timeout_s, **kwargs)
    except subprocess.TimeoutExpired as err:
        raise CheckFailed(f"`{' '.join(argv)}` did not finish in {timeout_s:.0f} s:\n{err.output or ''}") from None
    if check and done.returncode != 0:
        raise CheckFailed(f"`{' '.join(argv)}` exited {done.returncode}:\n{done.stdout[-4000:]}")
    return done


# ------------------------------------------------------------------------------ the engine
def docker_engine() -> None:
    """Exit 3 with one clear line unless a Docker engine answers here."""
    if shutil.which("docker") is None:
        print("compose-docker: Docker is absent here (no `docker` command). This check needs a Docker "
              "engine: e.g. `apt-get install -y docker.io docker-compose` and `dockerd &`.", file=sys.stderr)
        raise SystemExit(DOCKER_ABSENT)
    info = subprocess.run(["docker", "info", "--format", "{{.ServerVersion}}"], capture_output=True, text=True,
                          timeout=60)
    if info.returncode != 0:
        print(f"compose-docker: no Docker engine answers (`docker info`: {info.stderr.strip().splitlines()[-1:]}). "
              "Start one (e.g. `dockerd > /tmp/dockerd.log 2>&1 &`) and run this again.", file=sys.stderr)
        raise SystemExit(DOCKER_ABSENT)
    say(f"Docker engine {info.stdout.strip()}")


def compose_command(choice: str) -> list[str]:
    """Compose v2 (`docker compose`) or v1 (`docker-compose`), as asked or whichever is here."""
    candidates = {"v2": ["docker", "compose"], "v1": ["docker-compose"]}
    order = ["v2", "v1"] if choice == "auto" else [choice]
    for name in order:
        argv = candidates[name]
        if shutil.which(argv[0]) and subprocess.run(argv + ["version"], capture_output=True,
                                                    timeout=60).returncode == 0:
            version = subprocess.run(argv + ["version"], capture_output=True, text=True, timeout=60).stdout
            say(f"compose: {' '.join(argv)} ({version.strip().splitlines()[0]})")
            return argv
    print(f"compose-docker: no Compose here ({' or '.join(' '.join(candidates[n]) for n in order)}): "
          "install docker-compose (v1.29) or the Compose v2 plugin.", file=sys.stderr)
    raise SystemExit(DOCKER_ABSENT)


def has_image(name: str) -> bool:
    return subprocess.run(["docker", "image", "inspect", name], capture_output=True, timeout=60).returncode == 0


def apt_mirror() -> str:
    """The Debian mirror this machine's apt uses (deb822 .sources or one-line sources.list)."""
    files = sorted(Path("/etc/apt/sources.list.d").glob("*.sources")) + [Path("/etc/apt/sources.list")]
    for path in files:
        if not path.is_file():
            continue
        text = path.read_text()
        for match in re.finditer(r"^URIs:\s*(\S+)", text, re.MULTILINE):
            if "security" not in match.group(1):
                return match.group(1)
        for match in re.finditer(r"^deb\s+(?:\[[^\]]*\]\s+)?(\S+)\s+bookworm\b", text, re.MULTILINE):
            return match.group(1)
    raise CheckFailed("no Debian mirror found in /etc/apt/sources.list.d/*.sources or /etc/apt/sources.list")


def build_base(name: str, workdir: Path) -> float:
    """A Debian bookworm minbase with python3, venv and CA certificates, imported as ``name``."""
    started = time.monotonic()
    if has_image(name):
        say(f"base image {name}: present")
        return 0.0
    if not name.startswith("local/"):
        run(["docker", "pull", name], 1800)
        return time.monotonic() - started
    if shutil.which("debootstrap") is None:
        raise CheckFailed(f"base image {name} is missing and debootstrap is not installed "
                          "(apt-get install -y debootstrap)")
    rootfs = workdir / "rootfs"
    run(["debootstrap", "--variant=minbase", "--include=python3,python3-venv,ca-certificates", "bookworm",
         str(rootfs), apt_mirror()], 1800)
    tar = subprocess.Popen(["tar", "-C", str(rootfs), "-c", "."], stdout=subprocess.PIPE)
    try:
        imported = subprocess.run(["docker", "import", "-", name], stdin=tar.stdout, capture_output=True,
                                  text=True, timeout=600)
    finally:
        tar.stdout.close()
        tar.wait(timeout=600)
    if imported.returncode != 0:
        raise CheckFailed(f"docker import {name}: {imported.stderr.strip()}")
    shutil.rmtree(rootfs, ignore_errors=True)
    return time.monotonic() - started


def pip_find_links() -> list[Path]:
    """The folders pip's configuration (and $PIP_FIND_LINKS) names as find-links."""
    words = os.environ.get("PIP_FIND_LINKS", "").split()
    listed = subprocess.run([sys.executable, "-m", "pip", "config", "list"], capture_output=True, text=True,
                            timeout=60)
    for line in listed.stdout.splitlines():
        key, _, value = line.partition("=")
        if key.strip().endswith("find-links"):
            words += value.strip().strip("'\"").split()
    return [Path(word.removeprefix("file://")) for word in words if not word.startswith(("http:", "https:"))]


def local_torch_wheel(explicit: str | None) -> Path | None:
    if explicit:
        path = Path(explicit)
        if not path.is_file():
            raise CheckFailed(f"--torch-wheel {path}: no such file")
        return path
    for folder in pip_find_links():
        wheels = sorted(folder.glob("torch-*+cpu-cp311-*.whl")) if folder.is_dir() else []
        if wheels:
            return wheels[-1]
    return None


def ca_bundle(explicit: str | None) -> Path | None:
    for candidate in (explicit, os.environ.get("PIP_CERT"), "/etc/ssl/certs/ca-certificates.crt"):
        if candidate and Path(candidate).is_file():
            return Path(candidate)
    return None


def stage(source: Path, folder: Path) -> str:
    """``source`` copied into the build context's docker-local/ (skipped when the same bytes
    are there: the build's layer cache keys on them); returns its name there."""
    folder.mkdir(exist_ok=True)
    target = folder / source.name
    if not (target.is_file() and filecmp.cmp(source, target, shallow=False)):
        shutil.copyfile(source, target)
    return source.name


def build_image(image: str, base: str, wheel: Path | None, ca: Path | None) -> float:
    started = time.monotonic()
    local = REPO / "docker-local"
    argv = ["docker", "build", "--network", "host", "--build-arg", f"BASE_IMAGE={base}"]
    if wheel is not None:
        argv += ["--build-arg", f"TORCH={stage(wheel, local)}"]
    if ca is not None:
        argv += ["--build-arg", f"PIP_CERT=/docker-local/{stage(ca, local)}"]
    run(argv + ["-t", image, str(REPO)], 3600)
    return time.monotonic() - started


# ------------------------------------------------------------------------------ the run
def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def tiny_data(workdir: Path, silos: int) -> Path:
    """The tiny synthetic preset (64 px frames) for ``silos`` silos, readable by the image's user."""
    data = workdir / f"tiny{silos}"
    if not (data / "manifest.json").is_file():
        run(FEDCDL + ["data", "synth", "--out", str(data), "--preset", "tiny", "--silos", str(silos), "--overwrite"], 900)
    for path in [workdir, *data.rglob("*"), data]:
        path.chmod(0o755 if path.is_dir() else 0o644)
    return data


class Project:
    """One compose project: up, its containers, and a down that leaves nothing behind."""

    def __init__(self, compose: list[str], name: str, file: Path) -> None:
        self.compose, self.name, self.file = compose, name, file

    def __call__(self, *args: str, timeout_s: float = 600, check: bool = True) -> subprocess.CompletedProcess:
        return run(self.compose + ["-p", self.name, "-f", str(self.file), *args], timeout_s, check=check,
                   cwd=self.file.parent)

    def containers(self) -> dict[str, str]:
        """service -> container id, from the labels Compose (v1 and v2) puts on its containers."""
        listed = run(["docker", "ps", "-a", "--filter", f"label=com.docker.compose.project={self.name}",
                      "--format", '{{.ID}} {{.Label "com.docker.compose.service"}}'], 120).stdout.split("\n")
        found: dict[str, str] = {}
        for line in filter(None, (row.strip() for row in listed)):
            cid, service = line.split()
            if service in found:
                raise CheckFailed(f"service {service}: more than one container")
            found[service] = cid
        return found

    def leftovers(self) -> dict[str, list[str]]:
        label = f"label=com.docker.compose.project={self.name}"
        found = {}
        for kind, argv in (("containers", ["docker", "ps", "-a", "-q", "--filter", label]),
                           ("volumes", ["docker", "volume", "ls", "-q", "--filter", label]),
                           ("networks", ["docker", "network", "ls", "-q", "--filter", label])):
            found[kind] = run(argv, 120, quiet=True).stdout.split()
        return found


def state(container: str) -> tuple[str, int]:
    out = run(["docker", "inspect", "-f", "{{.State.Status}} {{.State.ExitCode}}", container], 60, quiet=True)
    status, code = out.stdout.split()
    return status, int(code)


def wait_exited(containers: dict[str, str], timeout_s: float) -> dict[str, int]:
    end = time.monotonic() + timeout_s
    while True:
        states = {name: state(cid) for name, cid in containers.items()}
        if all(status in ("exited", "dead") for status, _ in states.values()):
            return {name: code for name, (_, code) in states.items()}
        if time.monotonic() > end:
            running = [name for name, (status, _) in states.items() if status not in ("exited", "dead")]
            raise CheckFailed(f"still running after {timeout_s:.0f} s: {', '.join(running)}")
        time.sleep(POLL_S)


def rounds_recorded(container: str, run_dir: str, silo: int) -> int:
    done = run(["docker", "exec", container, "sh", "-c", f"cat {run_dir}/records/silo-{silo}.jsonl 2>/dev/null"],
               60, check=False, quiet=True)
    return sum(1 for line in done.stdout.splitlines() if line.strip().endswith("}"))


def memory_run(args: argparse.Namespace, data: Path, out: Path) -> dict:
    argv = FEDCDL + ["run", "--bus", "memory", "--mode", "dfl", "--algo", args.algo, "--topology", args.topology,
                     "--overlay", args.overlay, "--rounds", str(args.rounds), "--batch-size", str(args.batch_size),
                     "--seed", str(args.seed), "--data", str(data), "--out", str(out)]
    run(argv, 3600)
    return json.loads((out / "summary.json").read_text())


def docker_run(args: argparse.Namespace, compose: list[str], data: Path, workdir: Path,
               timings: dict[str, float]) -> dict:
    """The compose file up in containers; returns the run's summary.json (copied out)."""
    port = free_port()
    file = workdir / "compose.yml"
    run(FEDCDL + ["compose", "--topology", args.topology, "--overlay", args.overlay, "--mode", "dfl", "--algo",
                  args.algo, "--rounds", str(args.rounds), "--batch-size", str(args.batch_size), "--seed",
                  str(args.seed), "--deadline", str(args.deadline), "--data", str(data), "--image", args.image,
                  "--network", "host", "--router-kind", "fedcdl", "--router-port", str(port), "--out", str(file)], 120)
    project = Project(compose, f"fedcdl-docker-{os.getpid()}", file)
    # the bridge-network file users run is validated by Compose itself, not run, here
    run(compose + ["-p", "fedcdl-gaia", "-f", str(REPO / "docker-compose.yml"), "config", "-q"], 120)
    project("config", "-q", timeout_s=120)
    run_id = re.search(r'"--run-id", "([^"]+)"', file.read_text()).group(1)
    run_dir = f"/runs/{run_id}"
    started = time.monotonic()
    try:
        project("up", "-d", "--no-build", timeout_s=args.timeout)
        containers = project.containers()
        say(f"{len(containers)} containers: {', '.join(sorted(containers))}")
        timings["containers"] = len(containers)
        if args.kill_silo is not None:
            victim = containers[f"silo-{args.kill_silo}"]
            end = time.monotonic() + args.timeout
            while rounds_recorded(victim, run_dir, args.kill_silo) < 1:
                if time.monotonic() > end or state(victim)[0] != "running":
                    raise CheckFailed(f"silo-{args.kill_silo} never recorded a round before the kill")
                time.sleep(POLL_S)
            run(["docker", "kill", victim], 60)
            say(f"killed silo-{args.kill_silo} ({victim[:12]}) after its first round")
        workers = {name: cid for name, cid in containers.items() if name != "router"}
        codes = wait_exited(workers, args.timeout)
        timings["up_to_coordinator_exit_s"] = time.monotonic() - started
        say(f"exit codes: {json.dumps(codes)}")
        out = workdir / "docker-run"
        shutil.rmtree(out, ignore_errors=True)
        run(["docker", "cp", f"{containers['coordinator']}:{run_dir}", str(out)], 300)
        (workdir / "compose.log").write_text(project("logs", "--no-color", timeout_s=300, check=False).stdout)
        summary_path = out / "summary.json"
        if not summary_path.exists():
            raise CheckFailed(f"no summary.json in the run directory copied out ({out}); logs: "
                              f"{workdir / 'compose.log'}")
        return json.loads(summary_path.read_text())
    finally:
        down = time.monotonic()
        project("down", "-v", "--remove-orphans", "--timeout", "10", timeout_s=600, check=False)
        timings["down_s"] = time.monotonic() - down
        left = project.leftovers()
        if any(left.values()):
            raise CheckFailed(f"left behind after down: {left}")
        say(f"project {project.name} down: no container, volume or network left")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--topology", default="gaia", help="underlay (default gaia: 11 silos)")
    parser.add_argument("--overlay", default="ring")
    parser.add_argument("--algo", default="cdl")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--deadline", type=float, default=60.0, help="longest wait for a round, s")
    parser.add_argument("--kill-silo", type=int, default=None, help="docker kill this silo after its first round")
    parser.add_argument("--compose", choices=("auto", "v1", "v2"), default="auto")
    parser.add_argument("--base-image", default="local/debian-py:bookworm",
                        help="Dockerfile BASE_IMAGE; local/... names are made with debootstrap when missing")
    parser.add_argument("--image", default="fedcdl:latest")
    parser.add_argument("--torch-wheel", default=None, help="[default: torch-*+cpu-cp311 in pip's find-links]")
    parser.add_argument("--ca-bundle", default=None, help="CA bundle pip trusts in the build "
                                                          "[default: $PIP_CERT or /etc/ssl/certs/ca-certificates.crt]")
    parser.add_argument("--no-build", action="store_true", help="use the image as it is")
    parser.add_argument("--workdir", default=None, help="[default: a new temp dir]")
    parser.add_argument("--timeout", type=float, default=1800.0, help="bound of each wait, s")
    args = parser.parse_args(argv)

    docker_engine()
    compose = compose_command(args.compose)
    workdir = Path(args.workdir or tempfile.mkdtemp(prefix="fedcdl-docker-")).resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    total = time.monotonic()
    try:
        timings["base_s"] = build_base(args.base_image, workdir)
        if not args.no_build:
            wheel, ca = local_torch_wheel(args.torch_wheel), ca_bundle(args.ca_bundle)
            say(f"torch: {wheel or 'the CPU index'}; CA bundle: {ca or 'the base image own'}")
            timings["build_s"] = build_image(args.image, args.base_image, wheel, ca)
        from fedcdl.topologies import load_underlay

        silos = load_underlay(args.topology).num_silos
        data = tiny_data(workdir, silos)
        summary = docker_run(args, compose, data, workdir, timings)
        say(f"docker run: status {summary['status']}, processes {json.dumps(summary['processes'])}")
        problems = []
        if args.kill_silo is None:
            if timings["containers"] != silos + 3:
                problems.append(f"{timings['containers']} containers, expected {silos + 3}")
            if summary["status"] != "complete":
                problems.append(f"status {summary['status']!r}, expected complete")
            started = time.monotonic()
            memory = memory_run(args, data, workdir / "memory-run")
            timings["memory_run_s"] = time.monotonic() - started
            if len(summary["backbone_hashes"]) != silos:
                problems.append(f"{len(summary['backbone_hashes'])} backbone hashes, expected {silos}")
            if summary["backbone_hashes"] != memory["backbone_hashes"]:
                problems.append(f"backbone hashes differ from the in-memory run: {summary['backbone_hashes']} "
                                f"vs {memory['backbone_hashes']}")
            else:
                say(f"{silos} backbone hashes equal to the in-memory run's")
        else:
            victim = f"silo-{args.kill_silo}"
            outcome = summary["processes"].get(victim)
            if summary["status"] != "degraded":
                problems.append(f"status {summary['status']!r}, expected degraded")
            if outcome in (None, "finished"):
                problems.append(f"the summary does not name {victim} as out (its outcome: {outcome!r})")
            else:
                say(f"degraded, {victim}: {outcome}")
            others = {name: why for name, why in summary["processes"].items() if name != victim and why != "finished"}
            if others:
                problems.append(f"besides {victim}, not finished: {others}")
        timings["total_s"] = time.monotonic() - total
        say("timings: " + json.dumps({k: round(v, 1) for k, v in timings.items()}))
        if problems:
            raise CheckFailed("; ".join(problems))
    except CheckFailed as err:
        say(f"FAILED: {err}")
        say(f"files: {workdir}")
        return 1
    say(f"OK ({workdir})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
