"""One way to write a figure: PNG bytes, atomically, readable by everyone the umask allows."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

from fedcdl.runtime.storage import atomic_write_bytes


def png_bytes(figure: Any, dpi: int = 110) -> bytes:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=dpi, bbox_inches="tight")
    return buffer.getvalue()


def save_png(figure: Any, path: str | Path, dpi: int = 110) -> Path:
    """Write ``figure`` to ``path`` (temporary file, fsync, rename); the caller closes it."""
    return atomic_write_bytes(path, png_bytes(figure, dpi))
