"""`fedcdl run` and friends as a user calls them: --version, --config precedence, --set, errors."""

from __future__ import annotations

import errno
import re
from importlib.metadata import version

import pytest
from typer.testing import CliRunner

from fedcdl.cli.app import app
from fedcdl.cli.common import os_error_line
from fedcdl.runtime.settings import RunConfig

runner = CliRunner()


def test_version():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.output.strip() == f"fedcdl {version('fedcdl')}"


def _run(tmp_path, triangle, *args: str):
    gml, data = triangle
    return runner.invoke(app, ["run", "--bus", "memory", "--topology", str(gml), "--data", str(data),
                               "--mode", "dfl", "--algo", "plain", *args])


def test_config_file_values_are_kept_unless_a_flag_is_given(tmp_path, triangle):
    """A file with lr 0.05, rounds 2, batch 4 runs with exactly those (flags unset), and a
    flag given changes only its own setting."""
    base = RunConfig().with_overrides(lr=0.05, rounds=2, batch_size=4, eval_every=2, deadline_s=33.0)
    config_file = tmp_path / "mine.toml"
    base.save(config_file)
    first = _run(tmp_path, triangle, "--config", str(config_file), "--out", str(tmp_path / "a"))
    assert first.exit_code == 0, first.output
    used = RunConfig.load(tmp_path / "a" / "config.toml")
    assert (used.train.lr, used.rounds, used.train.batch_size, used.eval_every, used.bus.deadline_s) == \
        (0.05, 2, 4, 2, 33.0)
    second = _run(tmp_path, triangle, "--config", str(config_file), "--rounds", "1", "--set", "train.weight_decay=0",
                  "--out", str(tmp_path / "b"))
    assert second.exit_code == 0, second.output
    used = RunConfig.load(tmp_path / "b" / "config.toml")
    assert used.rounds == 1 and used.train.weight_decay == 0.0
    assert (used.train.lr, used.train.batch_size, used.eval_every, used.bus.deadline_s) == (0.05, 4, 2, 33.0)


def test_without_a_file_the_flags_apply_to_the_defaults(tmp_path, triangle):
    result = _run(tmp_path, triangle, "--rounds", "1", "--lr", "0.002", "--out", str(tmp_path / "c"))
    assert result.exit_code == 0, result.output
    used = RunConfig.load(tmp_path / "c" / "config.toml")
    defaults = RunConfig()
    assert used.rounds == 1 and used.train.lr == 0.002
    assert used.train.batch_size == defaults.train.batch_size and used.bus.deadline_s == defaults.bus.deadline_s


def test_an_existing_run_is_never_overwritten(tmp_path, triangle):
    out = tmp_path / "d"
    assert _run(tmp_path, triangle, "--rounds", "1", "--out", str(out)).exit_code == 0
    before = (out / "summary.json").read_bytes()
    again = _run(tmp_path, triangle, "--rounds", "1", "--seed", "4", "--out", str(out))
    assert again.exit_code == 2 and "already holds a run" in again.output
    assert (out / "summary.json").read_bytes() == before
    forced = _run(tmp_path, triangle, "--rounds", "1", "--seed", "4", "--out", str(out), "--force")
    assert forced.exit_code == 0, forced.output
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("d.old-")]
    assert len(aside) == 1 and (aside[0] / "summary.json").read_bytes() == before


@pytest.mark.parametrize("args, message", [
    (["--set", "train.nonsense=1"], "unknown setting 'train.nonsense'"),
    (["--set", "lr"], "expected KEY=VALUE"),
    (["--lr", "-1"], "[train] lr: must be > 0"),
    (["--set", "algo=sgd"], "[run] algo: 'sgd' is not one of"),
    (["--codec", "stc"], "[train] codec: 'stc' compresses server-based FL"),
])
def test_bad_settings_are_one_line_naming_the_key(tmp_path, triangle, args, message):
    result = _run(tmp_path, triangle, *args, "--out", str(tmp_path / "e"))
    assert result.exit_code == 2
    assert message in result.output and "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_a_disk_error_is_one_line_naming_the_path(tmp_path, triangle):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    result = _run(tmp_path, triangle, "--rounds", "1", "--out", str(blocker / "run"))
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert re.fullmatch(rf"error: {re.escape(str(blocker))}.*: not a directory", result.output.strip())


def test_os_errors_read_as_path_and_reason():
    assert os_error_line(OSError(errno.ENOSPC, "No space left on device", "/runs/x/summary.json")) == \
        "/runs/x/summary.json: no space left on device"
    assert os_error_line(OSError(errno.EROFS, "Read-only file system", "/mnt/ro/run")) == \
        "/mnt/ro/run: read-only file system"
