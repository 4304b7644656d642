"""A generated compose file in real Docker containers (opt-in: ``pytest -m docker``).

Deselected by default, like ``slow``: the default suite assumes no Docker. Run them one at a
time (`pytest -m docker -n 0`): both build the same image. Each test runs
bench/compose_docker.py at 3 silos (host network, loopback only; the image is built from
this checkout, the base image made when missing); it fails, saying so, when no Docker
engine answers here. The 11-silo Gaia run is the script with its defaults.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "bench" / "compose_docker.py"
DOCKER_ABSENT = 3   # the script's exit status when no Docker engine or Compose answers

pytestmark = [pytest.mark.docker, pytest.mark.timeout(3600)]


def _script(*args: str, workdir: Path) -> str:
    done = subprocess.run([sys.executable, str(SCRIPT), "--topology", "random:3", "--workdir", str(workdir),
                           "--timeout", "900", *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          stdin=subprocess.DEVNULL, text=True, timeout=3300)
    assert done.returncode != DOCKER_ABSENT, f"Docker is absent here, so this test cannot run:\n{done.stdout}"
    assert done.returncode == 0, done.stdout[-6000:]
    return done.stdout


def test_the_file_runs_in_containers_as_the_in_memory_run_and_leaves_nothing(tmp_path):
    output = _script(workdir=tmp_path)
    assert "6 containers: coordinator, init, router, silo-0, silo-1, silo-2" in output
    assert "3 backbone hashes equal to the in-memory run's" in output
    assert "no container, volume or network left" in output


def test_a_killed_silo_container_leaves_the_run_degraded_and_named(tmp_path):
    output = _script("--rounds", "5", "--kill-silo", "1", workdir=tmp_path)
    assert "docker run: status degraded" in output and "degraded, silo-1: stopped after" in output
    assert "no container, volume or network left" in output
