"""`fedcdl topology ...`: underlays, overlays, consensus matrices and simulated cycle times.

`topologies` and matplotlib are imported inside the commands so that `fedcdl --help` stays fast.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(help="Underlays, overlays, consensus matrices and cycle times.", no_args_is_help=True)

_MODEL_BITS_HELP = "Model size M in bits [default: the DroNet backbone with BN buffers, x32]."
_COMPUTE_HELP = "Local computation time T_c per round, ms [default: the measured ResNet-8 step]."
_ACCESS_HELP = "Silo access-link capacity (up and down), bit/s [default: 1e10]."
_CORE_HELP = "Core-link capacity, bit/s, shared by a path's hops [default: 1e9]."


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code=2)


def _delay_model(model_bits: Optional[float], compute_ms: Optional[float], access_bps: Optional[float],
                 core_bps: Optional[float]):
    from fedcdl.topologies import DelayModel

    defaults = DelayModel()
    return DelayModel(model_bits=defaults.model_bits if model_bits is None else model_bits,
                      compute_ms=defaults.compute_ms if compute_ms is None else compute_ms,
                      access_bps=defaults.access_bps if access_bps is None else access_bps,
                      core_bps=defaults.core_bps if core_bps is None else core_bps)


def _delay_line(delay) -> str:
    return (f"M={delay.model_bits:,.0f} bits, T_c={delay.compute_ms:g} ms, "
            f"access={delay.access_bps:g} bit/s, core={delay.core_bps:g} bit/s")


@app.command()
def show(
    network: str = typer.Argument(..., help="Built-in network (gaia, amazon_us/nws, geantdistance, exodus, ebone) "
                                            "or a path to a Topology-Zoo-style .gml file."),
    overlay: str = typer.Option(..., "--overlay", "-o",
                                help="star, ring, mst, mbst, matcha, matcha_plus or complete."),
    model_bits: Optional[float] = typer.Option(None, "--model-bits", help=_MODEL_BITS_HELP),
    compute_ms: Optional[float] = typer.Option(None, "--compute-ms", help=_COMPUTE_HELP),
    access_bps: Optional[float] = typer.Option(None, "--access-bps", help=_ACCESS_HELP),
    core_bps: Optional[float] = typer.Option(None, "--core-bps", help=_CORE_HELP),
    seed: int = typer.Option(0, "--seed", help="Seed of MATCHA's per-round draws."),
    matcha_budget: float = typer.Option(0.5, "--matcha-budget", help="MATCHA's communication budget in (0, 1]."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of tables. [default: off]"),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Draw the overlay over the underlay to this PNG. [default: no plot]"),
) -> None:
    """One overlay on one network: edges, consensus matrix, spectral gap and cycle time."""
    from fedcdl.topologies import build_overlay

    try:
        delay = _delay_model(model_bits, compute_ms, access_bps, core_bps)
        built = build_overlay(network, overlay, delay, seed=seed, matcha_budget=matcha_budget)
    except ValueError as err:
        raise _fail(str(err)) from err
    if plot is not None:
        _write_plot(built, plot)
    if as_json:
        typer.echo(json.dumps(built.to_json()))
        return
    _print_overlay(built)
    if plot is not None:
        typer.echo(f"plot written to {plot}")


@app.command()
def table(
    model_bits: Optional[float] = typer.Option(None, "--model-bits", help=_MODEL_BITS_HELP),
    compute_ms: Optional[float] = typer.Option(None, "--compute-ms", help=_COMPUTE_HELP),
    access_bps: Optional[float] = typer.Option(None, "--access-bps", help=_ACCESS_HELP),
    core_bps: Optional[float] = typer.Option(None, "--core-bps", help=_CORE_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of a table. [default: off]"),
) -> None:
    """Simulated cycle time (ms) of every overlay on every built-in network."""
    from fedcdl.topologies import NETWORKS, OVERLAYS, build_overlay, load_underlay

    try:
        delay = _delay_model(model_bits, compute_ms, access_bps, core_bps)
    except ValueError as err:
        raise _fail(str(err)) from err
    rows = {network: {name: build_overlay(network, name, delay).cycle_time_ms for name in OVERLAYS}
            for network in NETWORKS}
    if as_json:
        typer.echo(json.dumps({"delay": delay.to_json(), "unit": "ms", "cycle_time_ms": rows}))
        return
    from rich import box
    from rich.console import Console
    from rich.table import Table

    grid = Table(title="Cycle time (ms)", caption=_delay_line(delay), box=box.SIMPLE_HEAD, show_edge=False, padding=(0, 1), collapse_padding=True)
    grid.add_column("network (silos)", no_wrap=True)
    for name in OVERLAYS:
        header = name.replace("_plus", "+")
        grid.add_column(header, justify="right", no_wrap=True, min_width=len(header))
    for network, times in rows.items():
        grid.add_row(f"{network} ({load_underlay(network).num_silos})", *(f"{times[name]:.1f}" for name in OVERLAYS))
    Console().print(grid)


def _print_overlay(built) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    summary = Table(show_header=False, title=f"{built.network} / {built.name}")
    summary.add_column("what")
    summary.add_column("value")
    summary.add_row("silos", str(built.num_silos))
    summary.add_row("directed edges", str(len(built.edges)))
    if built.server is not None:
        summary.add_row("server", f"{built.server} ({built.underlay.node_names[built.server]})")
    summary.add_row("time-varying", "yes (MATCHA, A(k) drawn per round)" if built.time_varying else "no")
    if built.schedule is not None:
        summary.add_row("matchings", str(len(built.schedule.matchings)))
        summary.add_row("alpha", f"{built.schedule.alpha:.4f}")
    summary.add_row("spectral gap", f"{built.spectral_gap:.4f}" + (" (of E[A])" if built.time_varying else ""))
    summary.add_row("cycle time", f"{built.cycle_time_ms:.1f} ms")
    summary.add_row("delay model", _delay_line(built.delay))
    console.print(summary)
    silos = Table(title="in-neighbours (row i of A)" + (", expected" if built.time_varying else ""))
    silos.add_column("silo", justify="right")
    silos.add_column("name")
    silos.add_column("self weight", justify="right")
    silos.add_column("in-neighbours: weight")
    matrix = built.expected_matrix()
    for i, name in enumerate(built.underlay.node_names):
        weights = ", ".join(f"{j}: {matrix[i, j]:.3f}" for j in range(built.num_silos)
                            if j != i and abs(matrix[i, j]) > 1e-12)
        silos.add_row(str(i), name, f"{matrix[i, i]:.3f}", weights)
    console.print(silos)


def _write_plot(built, path: Path) -> None:
    """Underlay links in grey, overlay edges in colour (arrows where directed), at (longitude,
    latitude) where the data has them, else an MDS embedding of path distances; written to a
    temporary file beside `path`, then moved into place."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    underlay = built.underlay
    xy = underlay.layout_xy()
    figure, axes = plt.subplots(figsize=(8, 6), dpi=120)
    for u, v, _ in underlay.links:
        axes.plot(xy[[u, v], 0], xy[[u, v], 1], color="0.82", linewidth=0.8, zorder=1)
    edge_set = set(built.edges)
    for u, v in built.edges:
        if (v, u) in edge_set:
            if u < v:
                axes.plot(xy[[u, v], 0], xy[[u, v], 1], color="tab:blue", linewidth=1.6, zorder=2)
        else:
            axes.annotate("", xy=xy[v], xytext=xy[u], zorder=2,
                          arrowprops={"arrowstyle": "-|>", "color": "tab:blue", "linewidth": 1.6,
                                      "shrinkA": 6, "shrinkB": 6})
    colours = ["tab:red" if i == built.server else "tab:orange" for i in range(built.num_silos)]
    axes.scatter(xy[:, 0], xy[:, 1], s=40, c=colours, zorder=3, edgecolors="black", linewidths=0.5)
    if built.num_silos <= 40:
        for i, name in enumerate(underlay.node_names):
            axes.annotate(name, xy[i], xytext=(4, 4), textcoords="offset points", fontsize=7, zorder=4)
    geographic = underlay.positions is not None
    axes.set_xlabel("longitude (deg)" if geographic else "MDS of path distance (km)")
    axes.set_ylabel("latitude (deg)" if geographic else "MDS of path distance (km)")
    axes.set_title(f"{built.network} / {built.name}: cycle time {built.cycle_time_ms:.1f} ms, "
                   f"spectral gap {built.spectral_gap:.3f}", fontsize=10)
    axes.set_aspect("equal", adjustable="datalim")
    figure.tight_layout()
    from fedcdl.runtime.plots import save_png

    try:
        save_png(figure, path, dpi=100)
    finally:
        plt.close(figure)
