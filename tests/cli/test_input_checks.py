"""Every input of `fedcdl run` is checked before anything is generated or created: a refused
command leaves no run directory and no generated data set, and the corrected command runs."""

from __future__ import annotations

import json
import os
import shutil
import socket

import pytest
from typer.testing import CliRunner

from fedcdl.cli.app import app
from fedcdl.launch.runner import new_run_dir
from fedcdl.runtime.rundir import RunDir
from fedcdl.runtime.settings import RunConfig

runner = CliRunner()


@pytest.fixture
def empty_cache(tmp_path, monkeypatch):
    """FEDCDL_CACHE pointing at a folder that does not exist yet: any generation would make it."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("FEDCDL_CACHE", str(cache))
    monkeypatch.chdir(tmp_path)  # the default --out (runs/<run id>) would land here
    return cache


def _refused(result, *words: str) -> None:
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    for word in words:
        assert word in result.output, result.output


def test_an_unknown_model_is_refused_before_any_data_is_generated(tmp_path, empty_cache):
    out = tmp_path / "run"
    _refused(runner.invoke(app, ["run", "--model", "resnet", "--out", str(out)]), "resnet")
    assert not out.exists() and not empty_cache.exists() and not (tmp_path / "runs").exists()


def test_an_unknown_model_in_a_config_file_is_refused_before_any_data_is_generated(tmp_path, empty_cache):
    """The file's values do not go through the flag's choice: the run's own check catches them."""
    config = tmp_path / "mine.toml"
    text = RunConfig().save(config).read_text().replace('model = "dronet"', 'model = "resnet"')
    config.write_text(text)
    out = tmp_path / "run"
    _refused(runner.invoke(app, ["run", "--config", str(config), "--out", str(out)]), "[run] model", "resnet")
    assert not out.exists() and not empty_cache.exists()


def _run(triangle, *args):
    gml, data = triangle
    return runner.invoke(app, ["run", "--bus", "memory", "--topology", str(gml), "--mode", "dfl", "--algo", "plain",
                               "--rounds", "1", *args])


def test_a_bad_overlay_leaves_nothing_and_the_fix_is_not_refused(tmp_path, triangle, empty_cache):
    out = tmp_path / "run"
    _refused(_run(triangle, "--data", str(triangle[1]), "--set", "overlay=rung", "--out", str(out)), "overlay",
             "rung")
    assert not out.exists()
    fixed = _run(triangle, "--data", str(triangle[1]), "--overlay", "ring", "--rounds", "2", "--out", str(out))
    assert fixed.exit_code == 0, fixed.output
    assert (out / "summary.json").exists()
    # and, as `fedcdl demo`, it says where the cycle time went (docs/CYCLE_TIME.md)
    breakdown = next(line for line in fixed.output.splitlines() if line.startswith("per silo and round, mean:"))
    for part in ("compute", "encode + publish", "transfer + receive", "waiting", "mixing", "= silo cycle"):
        assert part in breakdown, breakdown


def test_a_missing_data_cache_leaves_nothing(tmp_path, triangle, empty_cache):
    out = tmp_path / "run"
    _refused(_run(triangle, "--data", str(tmp_path / "nope"), "--out", str(out)), "nope", "manifest.json")
    assert not out.exists() and not empty_cache.exists()


def test_a_corrupt_manifest_leaves_nothing(tmp_path, triangle, empty_cache):
    data = tmp_path / "data"
    shutil.copytree(triangle[1], data)
    (data / "manifest.json").write_text("{ not json")
    out = tmp_path / "run"
    _refused(_run(triangle, "--data", str(data), "--out", str(out)), "manifest")
    assert not out.exists()


def test_a_cache_with_missing_files_leaves_nothing(tmp_path, triangle, empty_cache):
    data = tmp_path / "data"
    shutil.copytree(triangle[1], data)
    manifest = json.loads((data / "manifest.json").read_text())
    victim = next(name for name in manifest["sha256"] if (data / name).is_file())
    (data / victim).unlink()
    out = tmp_path / "run"
    _refused(_run(triangle, "--data", str(data), "--out", str(out)), victim)
    assert not out.exists()


def test_an_image_size_the_cache_does_not_hold_is_refused(tmp_path, triangle, empty_cache):
    """--image-size 32 with a 64 px cache would train at 64 px and report it as 32."""
    out = tmp_path / "run"
    _refused(_run(triangle, "--data", str(triangle[1]), "--image-size", "32", "--out", str(out)),
             "--image-size 32", "64 px")
    assert not out.exists()
    same = _run(triangle, "--data", str(triangle[1]), "--image-size", "64", "--out", str(out))
    assert same.exit_code == 0, same.output


def test_a_cache_for_another_silo_count_is_refused(tmp_path, triangle, gaia_tiny, empty_cache):
    out = tmp_path / "run"
    _refused(_run(triangle, "--data", str(gaia_tiny), "--out", str(out)), "11 silos", "3 silos")
    assert not out.exists()


def test_a_port_in_use_is_refused_before_anything_starts(tmp_path, triangle, empty_cache):
    gml, data = triangle
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        out = tmp_path / "run"
        result = runner.invoke(app, ["run", "--bus", "zenoh", "--topology", str(gml), "--data", str(data),
                                     "--mode", "dfl", "--algo", "plain", "--rounds", "1",
                                     "--set", f"bus.base_port={port - 2}", "--out", str(out)])
        _refused(result, "base_port", str(port), "silo 1")
        assert not out.exists()


def test_ports_past_65535_are_refused():
    from fedcdl.launch.runner import check_ports

    config = RunConfig().with_overrides(**{"bus.kind": "zenoh", "bus.base_port": 65000, "silos": 600})
    with pytest.raises(ValueError, match="above 65535"):
        check_ports(config)


# -- what a run that fails before its first round leaves --------------------------------------

def test_a_run_that_fails_before_any_round_leaves_no_directory(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(RuntimeError), new_run_dir(out) as layout:
        RunConfig().save(layout.config)
        (layout.logs / "forkserver.log").write_text("ValueError: no\n")
        raise RuntimeError("the fork server started 0 of 4 processes")
    assert not out.exists()


def test_a_failed_start_in_an_existing_folder_keeps_what_was_there(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(RuntimeError), new_run_dir(out) as layout:
        RunConfig().save(layout.config)
        raise RuntimeError("late")
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    with new_run_dir(out) as layout:  # and the folder is claimable again
        assert layout.root == out


def test_a_run_that_recorded_a_round_is_kept_whatever_happens_next(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt), new_run_dir(out) as layout:
        RunConfig().save(layout.config)
        layout.silo_records(0).write_text('{"round": 0}\n')
        raise KeyboardInterrupt
    assert RunDir(out).silo_records(0).read_text() == '{"round": 0}\n' and RunDir(out).config.exists()


def test_a_fork_server_that_cannot_start_says_why(tmp_path):
    """A real fork server on a run directory without its config: the error names the cause,
    not only the log file that holds it."""
    from fedcdl.launch.launcher import Children

    run_dir = RunDir(tmp_path / "run").create()
    children = Children()
    try:
        with pytest.raises(RuntimeError) as caught:
            children.start_forked([0], run_dir.root, run_dir.logs / "forkserver.log", dict(os.environ),
                                  coordinator=True, timeout_s=60.0)
    finally:
        children.stop_all()
    message = str(caught.value)
    assert "started 0 of 2 processes" in message and "config" in message and "forkserver.log" in message, message


# -- a role process started by hand ---------------------------------------------------------------

@pytest.mark.parametrize("command", [["silo", "--id", "0"], ["coordinator"]])
def test_a_role_on_a_missing_run_directory_is_one_line_and_exit_2(tmp_path, command):
    result = runner.invoke(app, [*command, "--run-dir", str(tmp_path / "nowhere")])
    _refused(result, "config.toml")
    assert len(result.output.strip().splitlines()) == 1


def test_a_role_with_a_bad_secret_or_id_is_refused_before_it_starts(tmp_path):
    layout = RunDir(tmp_path / "run").create()
    RunConfig().with_overrides(silos=3, **{"bus.kind": "zenoh"}).save(layout.config)
    _refused(runner.invoke(app, ["silo", "--run-dir", str(layout.root), "--id", "0"]), "secret")
    layout.write_secret()
    os.chmod(layout.secret, 0o644)
    _refused(runner.invoke(app, ["coordinator", "--run-dir", str(layout.root)]), "chmod 600")
    os.chmod(layout.secret, 0o600)
    _refused(runner.invoke(app, ["silo", "--run-dir", str(layout.root), "--id", "3"]), "--id 3", "3 silos")
