"""`fedcdl chaos`: the chaos suite (launch/chaos.py), one bounded real run per scenario."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from typer.core import TyperCommand

from fedcdl.cli.common import console, fail, one_line_errors

SCENARIO_HELP = "scenario(s) to run (repeatable): {names} [default: all]"


def scenario_names() -> list[str]:
    """The scenarios of the suite's registry (launch/chaos.py), loaded only when asked for:
    importing the launcher costs every other command a second."""
    from fedcdl.launch.chaos import SCENARIOS

    return list(SCENARIOS)


class ChaosCommand(TyperCommand):
    """`fedcdl chaos`, whose --help names every scenario the registry holds at the time it is read."""

    def format_help(self, ctx, formatter) -> None:
        from rich.markup import escape

        for param in self.params:
            if param.name == "scenario":
                param.help = escape(SCENARIO_HELP.format(names=", ".join(scenario_names())))
        super().format_help(ctx, formatter)


def _complete_scenario(incomplete: str) -> list[str]:
    return [name for name in scenario_names() if name.startswith(incomplete)]


def chaos(
    scenario: Optional[list[str]] = typer.Option(None, "--scenario", help=SCENARIO_HELP.format(names="see --help"),
                                                 autocompletion=_complete_scenario),
    topology: str = typer.Option("gaia", help="underlay network (a .gml path too)"),
    rounds: int = typer.Option(8, min=4, help="rounds of each run"),
    seed: int = typer.Option(0, min=0, help="seed of the faults (and of the run)"),
    image_size: int = typer.Option(64, min=16, help="frame size of the built-in synthetic set"),
    data: Optional[Path] = typer.Option(None, help="dataset cache [default: the built-in tiny synthetic set]"),
    out: Path = typer.Option(Path("runs") / "chaos", help="where each scenario's run directory goes"),
    timeout: float = typer.Option(900.0, help="bound of each scenario, s"),
) -> None:
    """Real runs over real Zenoh with faults injected; prints rounds completed, longest wait,
    lost records (must be 0) and exit status per scenario, and writes OUT/chaos.json."""
    from rich.table import Table

    from fedcdl.launch.chaos import SCENARIOS, run_scenario
    from fedcdl.launch.data import synthetic_dataset, topology_silos
    from fedcdl.runtime.storage import atomic_write_json

    names = scenario or list(SCENARIOS)
    unknown = sorted(set(names) - set(SCENARIOS))
    if unknown:
        raise fail(f"--scenario: no scenario {unknown}; known: {', '.join(SCENARIOS)}")
    with one_line_errors():
        if data is None:
            data = synthetic_dataset("tiny", topology_silos(topology), image_size, announce=console.print)
        outcomes = []
        for name in names:
            console.print(f"[bold]{name}[/]: {topology}, {rounds} rounds, seed {seed} ...")
            outcome = run_scenario(SCENARIOS[name], out / f"{name}-s{seed}", Path(data), topology, rounds, seed,
                                   timeout)
            outcomes.append(outcome)
            console.print(f"  {'[green]ok[/]' if outcome.passed else '[red]FAILED[/]'}: survivors "
                          f"{outcome.survivor_rounds_min}-{outcome.survivor_rounds_max}/{outcome.rounds} rounds "
                          f"({outcome.skipped_rounds} skipped), longest "
                          f"wait {outcome.longest_wait_s:.1f} s, lost records {outcome.lost_records}, exit "
                          f"{outcome.exit_status}, {outcome.wall_s:.0f} s")
        atomic_write_json(out / "chaos.json", [o.as_row() for o in outcomes])
    table = Table(title=f"chaos: DFL ring on {topology}, {rounds} rounds, seed {seed}")
    for column in ("scenario", "killed", "survivors' rounds", "skipped", "every survivor finished", "longest wait s",
                   "lost records", "exit", "status", "orphans", "wall s", "verdict"):
        table.add_column(column)
    for o in outcomes:
        table.add_row(o.scenario, str(len(o.killed)), f"{o.survivor_rounds_min}-{o.survivor_rounds_max}",
                      str(o.skipped_rounds),
                      "yes" if o.survivors_finished else "no", f"{o.longest_wait_s:.1f}", str(o.lost_records),
                      str(o.exit_status), o.status, str(o.orphans), f"{o.wall_s:.0f}",
                      "ok" if o.passed else "FAILED")
    console.print(table)
    raise typer.Exit(0 if all(o.passed for o in outcomes) else 1)
