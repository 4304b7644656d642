"""What the commands share: errors as one line, run settings from flags, progress, the summary table."""

from __future__ import annotations

import contextlib
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Literal, Optional

import typer
from typer.core import TyperCommand
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from fedcdl.runtime.storage import os_error_line

console = Console(soft_wrap=True)  # a path or a result line is never broken across lines
errors = Console(stderr=True, soft_wrap=True)  # an error is one line, however long


def fail(message: str, code: int = 2) -> typer.Exit:
    """Print ``error: message`` on stderr and return the Exit to raise."""
    errors.print(f"[bold red]error:[/] {escape(message)}", highlight=False)
    return typer.Exit(code)


@contextlib.contextmanager
def one_line_errors(code: int = 2) -> Iterator[None]:
    """Bad input and disk trouble end the command with one line, never a traceback."""
    from fedcdl.runtime.settings import ConfigError

    try:
        yield
    except typer.Exit:
        raise
    except OSError as err:  # read-only or full disk, permission, missing file
        raise fail(os_error_line(err), code) from None
    except (ConfigError, ValueError, RuntimeError) as err:
        raise fail(str(err), code) from None


# -- run settings from flags ---------------------------------------------------------------------
# Every flag of `run`, `demo` and `prepare` that is a run setting defaults to None, "not given":
# the settings are the config file's (or the defaults of runtime/settings.py) with only the
# flags actually given applied. This table names the setting each flag sets.
SETTING_OF_FLAG = {
    "mode": "mode", "algo": "algo", "model": "model", "topology": "topology", "overlay": "overlay",
    "rounds": "rounds", "local_steps": "local_steps", "seed": "seed", "bus": "bus.kind", "data": "data",
    "batch_size": "batch_size", "lr": "lr",
    "eval_every": "eval_every", "eval_frames": "eval_frames", "deadline": "deadline_s", "codec": "codec",
    "zenoh_mode": "zenoh_mode", "router": "routers", "emulate_wan": "emulate_wan",
    "matcha_budget": "matcha_budget", "checkpoint_every": "checkpoint_every",
    "precision": "precision", "memory_format": "memory_format", "input_norm": "input_norm",
    "conv_init": "conv_init", "head_init": "head_init", "conv_padding": "conv_padding", "label_step": "label_step",
}


def default_of(key: str) -> Any:
    from fedcdl.runtime.settings import RunConfig

    key = SETTING_OF_FLAG.get(key, key)
    if key.startswith("method."):
        from fedcdl.learn.method import default_of as method_default

        return method_default(key)
    return RunConfig().get(key)


def with_method_flags(command: Callable[..., Any], panel: str | None = None) -> Callable[..., Any]:
    """``command`` with every registered method's flags (learn/method.py: a settings field with a
    ``flag``) as options in ``panel``; their given values reach it as ``methods``, settings key
    -> value. A method added to the registry (or a plug-in) brings its flags here."""
    import functools
    import inspect
    from typing import Optional

    from fedcdl.learn.method import method_flags

    flags = {f.flag.replace("-", "_"): f for f in method_flags()}
    signature = inspect.signature(command)
    params = [p for p in signature.parameters.values() if p.name != "methods"]
    for name, flag in flags.items():
        option = typer.Option(None, f"--{flag.flag}", help=setting_help(flag.key, flag.help), rich_help_panel=panel)
        kind = Literal[flag.choices] if flag.choices else flag.kind
        params.append(inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=option,
                                        annotation=Optional[kind]))

    @functools.wraps(command)
    def wrapper(**given: Any) -> Any:
        methods = {flags[name].key: given.pop(name) for name in flags if given.get(name) is not None}
        for name in flags:
            given.pop(name, None)
        return command(**given, methods=methods)

    wrapper.__signature__ = signature.replace(parameters=params)  # type: ignore[attr-defined]
    return wrapper


def shown(value: Any) -> str:
    """A default as help shows it: booleans as on/off, an empty tuple as none."""
    if isinstance(value, bool):
        return "on" if value else "off"
    if value in ((), "", None):
        return "none"
    if isinstance(value, tuple):
        return ", ".join(map(str, value))
    return str(value)


def with_default(text: str, default: Any) -> str:
    """Help text ending in ``[default: X]`` (help texts are plain text: :func:`plain_help`)."""
    return f"{text} [default: {shown(default)}]"


def plain_help(app: typer.Typer) -> typer.Typer:
    """Escape every option's and argument's help of ``app`` and its groups, once: typer renders
    help as rich markup, where a plain ``[default: X]`` reads as a tag and vanishes. Help texts
    are written as plain text; this is the one place that makes them so."""
    import inspect

    from typer.models import ParameterInfo

    callbacks = [command.callback for command in app.registered_commands]
    for group in app.registered_groups:
        plain_help(group.typer_instance)
    for callback in filter(None, callbacks):
        for parameter in inspect.signature(callback).parameters.values():
            info = parameter.default
            if isinstance(info, ParameterInfo) and info.help and not getattr(info, "_plain", False):
                info.help = escape(info.help)
                info._plain = True  # an OptionInfo shared by two commands is escaped once
    return app


def setting_help(key: str, text: str) -> str:
    """Help text that shows the setting's one true default (runtime/settings.py)."""
    return with_default(text, default_of(key))


def setting_choices(key: str) -> Any:
    """The names a setting accepts, as runtime/settings.py checks them, as a ``Literal`` type:
    typer shows it as a choice, completes it and refuses anything else (exit 2)."""
    from fedcdl.runtime.settings import choices_of

    return Literal[choices_of(SETTING_OF_FLAG.get(key, key))]


def registry_names(name: str) -> tuple[tuple[str, ...], dict[str, str]]:
    """The names one registry holds (algo, model, codec, overlay) and other spellings it accepts."""
    if name == "overlay":
        from fedcdl.topologies.overlays import OVERLAY_ALIASES, OVERLAYS

        return OVERLAYS, OVERLAY_ALIASES
    from fedcdl.learn import catalog

    from fedcdl.learn.method import methods

    names = {"algo": tuple(methods()), "model": catalog.MODELS, "codec": catalog.UPDATE_CODECS}
    return names[name], {}


REGISTRY_FLAGS: dict[str, str] = {}  # parameter name -> the registry its choices come from


def registry_option(key: str, text: str, panel: str | None = None, registry: str | None = None) -> Any:
    """A run-setting flag whose value is one of a registry's names (a method added there is a
    choice here). The registry is imported only when the flag is given, completed or shown
    (:class:`RegistryCommand`): importing the topologies and the method catalog would cost every
    command about a second."""
    registry = registry or key
    REGISTRY_FLAGS[key] = registry

    def check(value: Optional[str]) -> Optional[str]:
        if value is None:
            return None
        names, aliases = registry_names(registry)
        value = aliases.get(value, value)
        if value not in names:
            raise typer.BadParameter(f"{value!r} is not one of {', '.join(names)}")
        return value

    def complete(incomplete: str) -> list[str]:
        return [name for name in registry_names(registry)[0] if name.startswith(incomplete)]

    return typer.Option(None, help=setting_help(key, text), rich_help_panel=panel, callback=check,
                        autocompletion=complete, metavar="NAME")


class RegistryCommand(TyperCommand):
    """A command whose --help shows the registry flags' choices as they are when it is read."""

    def format_help(self, ctx: Any, formatter: Any) -> None:
        for param in self.params:
            if param.name in REGISTRY_FLAGS:
                param.metavar = "<" + "|".join(registry_names(REGISTRY_FLAGS[param.name])[0]) + ">"
        super().format_help(ctx, formatter)


def setting_option(key: str, text: str, panel: str | None = None, *names: str, **option: Any) -> Any:
    """A flag for one run setting: None (not given) by default, its help naming the setting's
    default, in ``panel`` of --help (its choices come from its type: :func:`setting_choices`)."""
    return typer.Option(None, *names, help=setting_help(key, text), rich_help_panel=panel, **option)


def given_settings(flags: dict[str, Any], sets: list[str] | None = None) -> dict[str, Any]:
    """The run settings of the flags that were given (not None), plus ``--set KEY=VALUE`` ones."""
    given = {}
    for flag, value in flags.items():
        if value is None or flag not in SETTING_OF_FLAG:
            continue
        if isinstance(value, Path):
            value = str(value.resolve())
        if isinstance(value, list):
            if not value:
                continue
            value = tuple(value)
        given[SETTING_OF_FLAG[flag]] = value
    for item in sets or []:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set {item!r}: expected KEY=VALUE, e.g. --set train.weight_decay=0.0")
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text  # a bare word is a string: --set bus.mac=blake3
        given[key.strip()] = value
    return given


def run_settings(config_file: Path | None, given: dict[str, Any], *, image_size: int | None = None,
                 run_id: str | None = None):
    """The file's settings (or the defaults) with only ``given`` applied, then completed with
    what the run derives (silos, run id, default dataset) and checked."""
    from fedcdl.launch.runner import resolve
    from fedcdl.runtime.settings import RunConfig

    base = RunConfig.load(config_file) if config_file is not None else RunConfig()
    where = f"{config_file} + flags" if config_file is not None else "flags"
    config = base.with_overrides(where=where, **given)
    if run_id is None and ("run_id" in given or "run.run_id" in given):  # --set run.run_id=X: this run's id
        run_id = config.run_id
    return resolve(config, run_id=run_id, image_size=image_size, keep_silos=config_file is not None,
                   announce=lambda line: console.print(f"[cyan]{line}[/]"))


# -- progress and the summary ---------------------------------------------------------------------
class RoundProgress:
    """A rich progress bar showing round, RMSE (the curve's frames) and cycle time."""

    def __init__(self, total: int, label: str) -> None:
        self.progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("{task.fields[status]}"), TimeElapsedColumn(), console=console,
                                 transient=False, refresh_per_second=2)  # rich's 10 a second: a thread's CPU a round
        self.task = self.progress.add_task(label, total=total, status="")
        self.rmse: float | None = None

    def __enter__(self) -> "RoundProgress":
        self.progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.stop()

    def __call__(self, round_k: int, record: Any) -> None:
        status = []
        if record is not None:
            rmse = getattr(record, "rmse", None)
            rmse = getattr(record, "curve_rmse", None) if rmse is None else rmse
            if rmse is not None:
                self.rmse = rmse
        if self.rmse is not None:
            status.append(f"RMSE {self.rmse:.4f}")
        cycle = getattr(record, "cycle_time_ms", None) if record is not None else None
        if cycle is not None and cycle == cycle:
            status.append(f"cycle {cycle:.0f} ms")
        self.progress.update(self.task, completed=round_k + 1, status="  ".join(status))


def _fmt(value: Any, digits: int = 4) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def print_summary(summary: dict[str, Any], root: Path) -> None:
    """The results table of a run, and where its run directory is."""
    table = Table(title=f"{summary['mode'].upper()} {summary['algo']} {summary['model']} on {summary['topology']}"
                        f" ({summary['silos']} silos, {summary['rounds']} rounds, bus {summary['bus']})")
    for column in ("method", "RMSE", "MAE", "params", "cycle ms (measured)", "cycle ms (simulated)"):
        table.add_column(column, justify="right" if column != "method" else "left")
    measured = (summary.get("cycle_time_ms_measured") or {}).get("mean")
    table.add_row(f"{summary['mode'].upper()}-{summary['algo']}", _fmt(summary.get("rmse")),
                  _fmt(summary.get("mae")), f"{summary.get('params') or 0:,}", _fmt(measured, 1),
                  _fmt(summary.get("cycle_time_ms_simulated"), 1))
    for name, scores in (summary.get("baselines") or {}).items():
        table.add_row(name.capitalize(), _fmt(scores.get("rmse")), _fmt(scores.get("mae")), "0", "-", "-")
    console.print(table)
    console.print(f"run directory: [bold]{root}[/]  (summary.json, records/, plots/)")


def print_cycle_breakdown(summary: dict[str, Any]) -> None:
    """Measured cycle time and where each silo's round went (docs/CYCLE_TIME.md), beside the
    delay model's simulated one, and the result against the Constant baseline."""
    measured = (summary.get("cycle_time_ms_measured") or {}).get("mean")
    parts = summary.get("cycle_time_breakdown_ms") or {}
    simulated = summary.get("cycle_time_ms_simulated")
    constant = (summary.get("baselines") or {}).get("constant", {}).get("rmse")
    if measured is not None:
        console.print(f"cycle time, measured: {measured:,.1f} ms a round (mean over rounds: the last silo done in "
                      f"round k-1 to the last silo done in round k, on the silos' clocks)")
    if parts.get("compute_ms") is not None:
        from fedcdl.runtime.cycle import LABELS, PARTS

        named = [f"{LABELS[p]} {parts[f'{p}_ms']:,.1f}" for p in PARTS if parts.get(f"{p}_ms") is not None]
        cycle = parts.get("silo_cycle_ms")
        total = f" = silo cycle {cycle:,.1f} ms" if cycle is not None else " ms"
        note = "" if parts.get("transfer_measured") else " (records without transfer times: it is in waiting)"
        console.print(f"per silo and round, mean: {' + '.join(named)}{total}{note}")
        if summary.get("cycle_time_clock"):
            console.print(f"  clocks: {summary['cycle_time_clock']}")
    if simulated is not None:
        console.print(f"cycle time, simulated (delay model, {summary.get('topology')} {summary.get('overlay')}, "
                      f"measured compute and message size): {simulated:,.1f} ms")
    if summary.get("rmse") is not None and constant:
        console.print(f"RMSE {summary['rmse']:.4f} = {summary['rmse'] / constant:.0%} of the Constant baseline "
                      f"({constant:.4f}) on the same {summary.get('test_frames')} test frames")
