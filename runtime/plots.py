"""One way to write a figure: PNG, SVG or PDF bytes, atomically, readable by everyone the umask allows.

The bytes depend on the figure alone (no creation date in SVG or PDF metadata, a fixed SVG id
salt), so a plot rebuilt from the same records is the same file."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

from fedcdl.runtime.storage import atomic_write_bytes

PLOT_FORMATS = ("png", "svg", "pdf")
_METADATA = {"png": {}, "svg": {"Date": None}, "pdf": {"CreationDate": None, "ModDate": None}}


def figure_bytes(figure: Any, fmt: str = "png", dpi: int = 110) -> bytes:
    if fmt not in PLOT_FORMATS:
        raise ValueError(f"plot format {fmt!r}: choose one of {', '.join(PLOT_FORMATS)}")
    import matplotlib

    buffer = io.BytesIO()
    with matplotlib.rc_context({"svg.hashsalt": "fedcdl"}):
        figure.savefig(buffer, format=fmt, dpi=dpi, bbox_inches="tight", metadata=_METADATA[fmt])
    return buffer.getvalue()


def png_bytes(figure: Any, dpi: int = 110) -> bytes:
    return figure_bytes(figure, "png", dpi)


def save_figure(figure: Any, path: str | Path, fmt: str = "png", dpi: int = 110) -> Path:
    """Write ``figure`` to ``path`` with its suffix set to ``fmt`` (temporary file, fsync,
    rename); returns the path written. The caller closes the figure."""
    path = Path(path).with_suffix(f".{fmt}")
    return atomic_write_bytes(path, figure_bytes(figure, fmt, dpi))


def save_png(figure: Any, path: str | Path, dpi: int = 110) -> Path:
    """Write ``figure`` to ``path`` as PNG (temporary file, fsync, rename); the caller closes it."""
    return atomic_write_bytes(path, png_bytes(figure, dpi))


def integer_axis(axis: Any) -> None:
    """Ticks on whole numbers only (rounds, steps): no round 2.5."""
    from matplotlib.ticker import MaxNLocator

    axis.set_major_locator(MaxNLocator(integer=True))


def legend_outside(ax: Any, **kwargs: Any) -> Any:
    """The legend to the right of the axes, off the data."""
    return ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, **kwargs)


SCHEME_WORDS = {"sfl": "server-based federated learning (SFL)", "dfl": "decentralized federated learning (DFL)",
                "cll": "centralized learning on the pooled frames (CLL)"}
METHOD_WORDS = {"plain": "plain averaging", "cdl": "CDL", "fedprox": "FedProx", "moon": "MOON",
                "scaffold": "SCAFFOLD", "tracking": "gradient tracking (DSGT)", "fedbn": "FedBN", "ditto": "Ditto"}


def run_title(summary: dict[str, Any]) -> str:
    """A run in words: method and model, scheme, overlay, topology, bus."""
    algo = str(summary.get("algo", ""))
    method = METHOD_WORDS.get(algo, algo)
    model = {"dronet": "DroNet", "fadnet": "FADNet"}.get(str(summary.get("model")), str(summary.get("model")))
    mode = str(summary.get("mode", ""))
    parts = [f"{method}, {model}", SCHEME_WORDS.get(mode, mode)]
    if mode == "dfl" and summary.get("overlay"):
        parts.append("no exchange (local only)" if summary["overlay"] == "isolated"
                     else f"{summary['overlay']} overlay")
    topology = Path(str(summary.get("topology", ""))).stem
    parts.append(f"{topology.capitalize() if topology.islower() else topology} topology")
    if mode != "cll":
        parts.append(f"{summary.get('bus', 'memory')} bus")
    if summary.get("codec") == "stc":
        parts.append("STC codec (STAR)")
    return ", ".join(parts)
