"""Per-round records: one JSON object per line, flushed and fsynced as each round ends.

A crash can at worst leave a torn last line, which :func:`read_jsonl` reports and skips.
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Any


class JsonlWriter:
    def __init__(self, path: str | os.PathLike, truncate: bool = False) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._handle = open(self.path, "w" if truncate else "a", encoding="utf-8")
        self._failed = False

    def write(self, row: dict[str, Any]) -> None:
        try:
            self._handle.write(json.dumps(row, sort_keys=True, default=_default) + "\n")
            self._handle.flush()
            os.fsync(self._handle.fileno())
        except OSError as err:
            self._failed = True  # the disk said no: what is not on disk is not claimed anywhere
            if err.filename is None:  # a flush or fsync names no file: name it
                raise OSError(err.errno, err.strerror, str(self.path)) from err
            raise

    def close(self) -> None:
        if self._handle.closed:
            return
        if self._failed:  # the unwritten tail would only fail again; the error was raised already
            with contextlib.suppress(OSError):
                self._handle.close()
            return
        self._handle.close()

    def __enter__(self) -> "JsonlWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _default(obj: Any) -> Any:
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def read_jsonl(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Rows of a JSONL file; a torn final line (crash mid-write) is dropped, any other bad line raises."""
    path = Path(path)
    rows: list[dict[str, Any]] = []
    lines = path.read_text(encoding="utf-8").splitlines()
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as err:
            if number == len(lines):
                break
            raise ValueError(f"{path}:{number}: not a JSON record: {err}") from None
    return rows


class JsonlTail:
    """The rows another process has appended to a JSONL file since the last :meth:`new_rows`,
    read from where that call stopped (a launcher watching a long run re-read and re-parsed the
    whole file five times a second). A line not yet ended by a newline waits for the next call;
    a file replaced (a resumed role rewrites its records) is read again from its start, its
    first rows, as many as were seen before, skipped."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self._inode: int | None = None
        self._offset = 0
        self._line = 0   # lines consumed from the current file
        self._rows = 0   # rows read from the current file
        self._skip = 0   # rows of a replaced file already given

    def new_rows(self) -> list[dict[str, Any]]:
        try:
            info = os.stat(self.path)
            if info.st_ino != self._inode or info.st_size < self._offset:
                self._skip, self._inode = max(self._skip, self._rows), info.st_ino
                self._offset = self._line = self._rows = 0
            with open(self.path, "rb") as handle:
                handle.seek(self._offset)
                data = handle.read()
        except FileNotFoundError:
            return []
        end = data.rfind(b"\n") + 1
        rows = []
        for line in data[:end].splitlines():
            self._line += 1
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as err:
                raise ValueError(f"{self.path}:{self._line}: not a JSON record: {err}") from None
            self._rows += 1
            if self._rows > self._skip:
                rows.append(row)
        self._offset += end
        return rows


def truncate_records(path: str | os.PathLike, after_round: int) -> None:
    """Keep only the rows of rounds < ``after_round`` (a resumed role rewrites the rest)."""
    from fedcdl.runtime.storage import atomic_write_text

    path = Path(path)
    if not path.exists():
        return
    rows = [row for row in read_jsonl(path) if int(row.get("round", -1)) < after_round]
    atomic_write_text(path, "".join(json.dumps(row, sort_keys=True) + "\n" for row in rows))


def refuse_to_forget(records: Path, start_round: int, who: str) -> None:
    """A resume that found no checkpoint would start over and truncate rounds it cannot replay."""
    if start_round == 0 and records.exists() and read_jsonl(records):
        raise ValueError(f"{who}: --resume found no checkpoint of this run in its checkpoints folder, and "
                         f"{records} holds rounds it could not replay; not starting over")
