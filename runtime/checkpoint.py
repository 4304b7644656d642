"""Checkpoints: every tensor of a role in one safetensors file, the rest as JSON metadata.

Written atomically (temporary file, fsync, rename) as ``round-<k>.safetensors`` under the
role's folder; the two newest are kept. Each file carries a sha256 of its tensors, so a
truncated or bit-flipped checkpoint is detected on load and the previous one is used.
No pickle: tensors are safetensors, everything else JSON.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from fedcdl.runtime.storage import atomic_write_bytes

log = logging.getLogger("fedcdl.checkpoint")

FORMAT = "fedcdl-checkpoint-1"
KEEP = 2
_NAME = re.compile(r"^round-(\d{6})\.safetensors$")


class CheckpointError(ValueError):
    """A checkpoint file is missing, truncated, corrupt or of another format."""


@dataclass
class Checkpoint:
    round: int               # the last completed round
    tensors: dict[str, torch.Tensor]
    meta: dict[str, Any]
    path: Path


def _digest(tensors: Mapping[str, torch.Tensor]) -> str:
    digest = hashlib.sha256()
    for name in sorted(tensors):
        value = tensors[name].contiguous()
        digest.update(name.encode())
        digest.update(str(tuple(value.shape)).encode() + str(value.dtype).encode())
        digest.update(value.reshape(-1).view(torch.uint8).numpy().tobytes() if value.numel() else b"")
    return digest.hexdigest()


def save_checkpoint(folder: Path, round_k: int, tensors: Mapping[str, torch.Tensor], meta: Mapping[str, Any],
                    keep: int = KEEP) -> Path:
    """Write the checkpoint of completed round ``round_k``; prune all but the ``keep`` newest."""
    from safetensors.torch import save

    folder = Path(folder)
    remove_stale_temporaries(folder)
    clean = {name: t.detach().cpu().contiguous().clone() for name, t in tensors.items()}
    header = {"format": FORMAT, "round": str(int(round_k)), "sha256": _digest(clean),
              "meta": json.dumps(dict(meta), sort_keys=True)}
    path = atomic_write_bytes(folder / f"round-{int(round_k):06d}.safetensors", save(clean, metadata=header))
    run_id = meta.get("run_id")
    ours = [p for p in list_checkpoints(folder) if run_id is None or _run_of(p) == run_id]
    for old in ours[keep:]:  # never another run's files, whatever their round numbers say
        old.unlink(missing_ok=True)
    return path


def remove_stale_temporaries(folder: Path) -> list[Path]:
    """Delete the half-written checkpoints a killed process left (``.round-*.tmp``): one
    process writes a role's folder, so any found when it saves or loads is stale."""
    removed = []
    if Path(folder).is_dir():
        for stale in Path(folder).glob(".round-*.tmp"):
            stale.unlink(missing_ok=True)
            removed.append(stale)
    return removed


def _run_of(path: Path) -> str | None:
    """The run id in a checkpoint's header, read without loading its tensors."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as handle:
            return json.loads((handle.metadata() or {}).get("meta", "{}")).get("run_id")
    except Exception:  # unreadable: not ours to judge here (load_latest reports it)
        return None


def list_checkpoints(folder: Path) -> list[Path]:
    """Checkpoint files of a role, newest first."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    found = [p for p in folder.iterdir() if _NAME.match(p.name)]
    return sorted(found, key=lambda p: p.name, reverse=True)


def load_checkpoint(path: Path) -> Checkpoint:
    from safetensors import safe_open

    path = Path(path)
    try:
        with safe_open(str(path), framework="pt") as handle:
            header = handle.metadata() or {}
            tensors = {name: handle.get_tensor(name) for name in handle.keys()}
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint") from None
    except Exception as err:  # safetensors raises its own error types on truncated headers/data
        raise CheckpointError(f"{path}: unreadable checkpoint ({type(err).__name__}: {err})") from None
    if header.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a {FORMAT} file (format {header.get('format')!r})")
    if header.get("sha256") != _digest(tensors):
        raise CheckpointError(f"{path}: checksum mismatch, the file is corrupt")
    try:
        meta = json.loads(header["meta"])
        round_k = int(header["round"])
    except (KeyError, ValueError) as err:
        raise CheckpointError(f"{path}: bad checkpoint metadata ({err})") from None
    return Checkpoint(round_k, tensors, meta, path)


def load_latest(folder: Path, at_most_round: int | None = None, run_id: str | None = None) -> Checkpoint | None:
    """The newest readable checkpoint of run ``run_id`` (optionally of a round <= ``at_most_round``).

    A corrupt newer file, or one of another run, is reported and skipped in favour of the
    previous one; None when the folder holds no usable checkpoint.
    """
    for stale in remove_stale_temporaries(folder):
        log.warning("%s: a half-written checkpoint (its writer was killed): removed", stale)
    for path in list_checkpoints(folder):
        match = _NAME.match(path.name)
        if at_most_round is not None and match and int(match.group(1)) > at_most_round:
            continue
        try:
            checkpoint = load_checkpoint(path)
        except CheckpointError as err:
            log.error("%s; falling back to the previous checkpoint", err)
            continue
        if run_id is not None and checkpoint.meta.get("run_id") != run_id:
            log.error("%s: a checkpoint of run %r, not of %r; skipped", path, checkpoint.meta.get("run_id"), run_id)
            continue
        return checkpoint
    return None


def available_rounds(folder: Path, run_id: str | None = None) -> set[int]:
    """Rounds of the readable, checksum-valid checkpoints of run ``run_id`` in ``folder``."""
    rounds = set()
    for path in list_checkpoints(folder):
        try:
            checkpoint = load_checkpoint(path)
        except CheckpointError as err:
            log.error("%s", err)
            continue
        if run_id is None or checkpoint.meta.get("run_id") == run_id:
            rounds.add(checkpoint.round)
    return rounds


def latest_round(folder: Path, run_id: str | None = None) -> int | None:
    checkpoint = load_latest(folder, run_id=run_id)
    return None if checkpoint is None else checkpoint.round
