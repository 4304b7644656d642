"""`--help` as a user reads it: every option shows its default (or that it is required), choices
are choices, `run`'s options sit in their panels, completion is on, and usage errors exit 2."""

from __future__ import annotations

import re

import pytest
import typer
from typer.testing import CliRunner

from fedcdl.cli.app import app
from fedcdl.runtime.settings import RunConfig

runner = CliRunner()
WIDE = {"COLUMNS": "260", "TERMINAL_WIDTH": "260"}  # one option a row
NO_DEFAULT = {"--help", "--version", "--install-completion", "--show-completion"}


def command_paths() -> list[list[str]]:
    """Every command of the app, as the words that name it (`data import` -> ["data", "import"])."""
    group = typer.main.get_command(app)
    paths = []

    def walk(command, words):
        children = getattr(command, "commands", None)
        if children:
            for name, child in children.items():
                walk(child, [*words, name])
        else:
            paths.append(words)

    walk(group, [])
    return paths


def render(words: list[str]) -> str:
    result = runner.invoke(app, [*words, "--help"], env=WIDE)
    assert result.exit_code == 0, result.output
    return result.output


def option_rows(text: str) -> dict[str, str]:
    """Option name -> its rendered row (continuation lines joined), from rich's panels."""
    rows: dict[str, str] = {}
    current = None
    for line in text.splitlines():
        body = line.strip("│ ").rstrip()
        match = re.match(r"^│\s+(--[\w-]+)", line)
        if match:
            current = match.group(1)
            rows[current] = body
        elif current is not None and line.startswith("│") and body and not body.startswith("-"):
            rows[current] += " " + body
        elif not line.startswith("│"):
            current = None
    return rows


@pytest.mark.parametrize("words", command_paths(), ids=lambda words: " ".join(words))
def test_every_option_shows_its_default(words):
    rows = option_rows(render(words))
    assert rows, f"no options parsed from `fedcdl {' '.join(words)} --help`"
    missing = [name for name, row in rows.items()
               if name not in NO_DEFAULT and "[default:" not in row and "[required]" not in row]
    assert not missing, f"fedcdl {' '.join(words)}: no default shown for {missing}"


def test_run_help_shows_the_settings_defaults():
    rows = option_rows(render(["run"]))
    defaults = RunConfig()
    assert "[default: memory]" in rows["--bus"] or f"[default: {defaults.bus.kind}]" in rows["--bus"]
    assert f"[default: {defaults.rounds}]" in rows["--rounds"]
    assert f"[default: {defaults.train.head_init}]" in rows["--head-init"]
    assert f"[default: {defaults.bus.deadline_s}]" in rows["--deadline"]
    assert "[default: 200" in rows["--image-size"]


def test_run_options_sit_in_panels_and_choices_are_choices():
    text = render(["run"])
    for panel in ("Run", "Training", "Method", "Bus", "Faults", "Performance"):
        assert re.search(rf"╭─ {panel} ─", text), panel
    rows = option_rows(text)
    assert "<cll|sfl|dfl>" in rows["--mode"]
    assert "dronet" in rows["--model"] and "<str>" not in rows["--model"]
    assert "ring" in rows["--overlay"] and "<str>" not in rows["--overlay"]
    assert "cdl" in rows["--algo"] and "<str>" not in rows["--algo"]
    assert "<memory|zenoh>" in rows["--bus"] or "<zenoh|memory>" in rows["--bus"]


def test_chaos_help_lists_every_scenario():
    from fedcdl.launch.chaos import SCENARIOS

    text = render(["chaos"])
    for name in SCENARIOS:
        assert name in text, name


def test_shell_completion_is_on():
    rows = option_rows(render([]))
    assert "--install-completion" in rows and "--show-completion" in rows


@pytest.mark.parametrize("args", [
    ["run", "--model", "resnet"],
    ["run", "--overlay", "rung"],
    ["run", "--rounds", "0"],
    ["run", "--no-such-flag"],
    ["data", "import", "--format", "aioz", "--root", "/nonexistent/fedcdl-root", "--out", "/nonexistent/fedcdl-out"],
    ["data", "inspect", "/nonexistent/fedcdl-cache"],
    ["chaos", "--scenario", "no_such_scenario"],
])
def test_usage_errors_exit_2(args):
    result = runner.invoke(app, args, env=WIDE)
    assert result.exit_code == 2, result.output


@pytest.mark.parametrize("words, expected", [
    ("fedcdl run --overlay ma", {"matcha", "matcha_plus"}),
    ("fedcdl run --bus ", {"memory", "zenoh"}),
    ("fedcdl run --model dr", {"dronet"}),
    ("fedcdl chaos --scenario lo", {"loss10", "loss50"}),
])
def test_shell_completion_offers_the_registries_names(words, expected):
    env = {"_FEDCDL_COMPLETE": "complete_bash", "COMP_WORDS": words, "COMP_CWORD": str(len(words.split(" ")) - 1)}
    result = runner.invoke(app, [], env=env, prog_name="fedcdl")
    assert set(result.output.split()) >= expected, result.output


def test_a_registry_alias_is_still_accepted(tmp_path, triangle):
    gml, data = triangle
    result = runner.invoke(app, ["run", "--bus", "memory", "--topology", str(gml), "--data", str(data), "--mode",
                                 "dfl", "--algo", "plain", "--overlay", "matcha+", "--rounds", "1",
                                 "--out", str(tmp_path / "run")], env=WIDE)
    assert result.exit_code == 0, result.output
    assert RunConfig.load(tmp_path / "run" / "config.toml").overlay == "matcha_plus"
