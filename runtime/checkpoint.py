"""Checkpoints: every tensor of a role in one safetensors file, the rest as JSON metadata.

Written atomically (temporary file, fsync, rename) as ``round-<k>.safetensors`` under the
role's folder; the two newest are kept. Each file carries a sha256 of its tensors, so a
truncated or bit-flipped checkpoint is detected on load and the previous one is used.
No pickle: tensors are safetensors, everything else JSON.

The file is laid out here, not by ``safetensors.torch.save``, which copies every tensor twice
on the way (a clone, then one bytes object of the whole file): here each tensor's bytes go from
its own memory to the hash and to the file. A CDL silo's checkpoint (309 tensors, 7.4 MB) took
37 ms of CPU the old way and takes 19 (bench/bench_checkpoint.py, 2-core EPYC). safetensors
reads every file, and files of the old writer load as before.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import struct
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from fedcdl.runtime.storage import atomic_write_chunks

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


# safetensors' names of the dtypes a role's state holds (parameters, optimiser moments, step
# counts, BN counters, RNG states)
_DTYPES = {torch.float64: "F64", torch.float32: "F32", torch.float16: "F16", torch.bfloat16: "BF16",
           torch.int64: "I64", torch.int32: "I32", torch.int16: "I16", torch.int8: "I8", torch.uint8: "U8",
           torch.bool: "BOOL"}
_MAX_HEADER = 64 * 2**20  # a header longer than this is not a checkpoint's


def _raw(value: torch.Tensor) -> Any:
    """A contiguous tensor's bytes in memory order, viewed, not copied (a numpy uint8 array)."""
    return value.reshape(-1).view(torch.uint8).numpy()


def _digest(tensors: Mapping[str, torch.Tensor]) -> str:
    digest = hashlib.sha256()
    for name in sorted(tensors):
        value = tensors[name].contiguous()
        digest.update(name.encode())
        digest.update(str(tuple(value.shape)).encode() + str(value.dtype).encode())
        if value.numel():
            digest.update(_raw(value))
    return digest.hexdigest()


def _layout(tensors: Mapping[str, torch.Tensor], metadata: Mapping[str, str]) -> list[Any]:
    """A safetensors file as chunks: the header's length (8 bytes, little-endian), the JSON
    header (space-padded to 8 bytes), then each tensor's bytes, largest element size first so
    that each starts aligned to its own (safetensors' own writer orders by dtype for the same reason)."""
    header: dict[str, Any] = {"__metadata__": dict(metadata)}
    chunks, offset = [], 0
    for name in sorted(tensors, key=lambda n: (-tensors[n].element_size(), n)):
        value = tensors[name]
        if value.dtype not in _DTYPES:
            raise CheckpointError(f"tensor {name!r}: dtype {value.dtype} has no safetensors name here")
        size = value.numel() * value.element_size()
        header[name] = {"dtype": _DTYPES[value.dtype], "shape": list(value.shape), "data_offsets": [offset, offset + size]}
        if size:
            chunks.append(_raw(value))
        offset += size
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    return [struct.pack("<Q", len(text)), text, *chunks]


def save_checkpoint(folder: Path, round_k: int, tensors: Mapping[str, torch.Tensor], meta: Mapping[str, Any],
                    keep: int = KEEP) -> Path:
    """Write the checkpoint of completed round ``round_k``; prune all but the ``keep`` newest.

    The tensors are read while this runs (the caller's, not copies): nothing may change them
    meanwhile, which holds for a role saving between its rounds."""
    folder = Path(folder)
    remove_stale_temporaries(folder)
    clean = {name: t.detach().cpu().contiguous() for name, t in tensors.items()}
    header = {"format": FORMAT, "round": str(int(round_k)), "sha256": _digest(clean),
              "meta": json.dumps(dict(meta), sort_keys=True)}
    if sys.byteorder == "little":
        chunks = _layout(clean, header)
    else:  # safetensors files are little-endian; its own writer swaps the bytes
        from safetensors.torch import save

        chunks = [save({name: t.clone() for name, t in clean.items()}, metadata=header)]
    path = atomic_write_chunks(folder / f"round-{int(round_k):06d}.safetensors", chunks)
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
    """The run id in a checkpoint's header, read without mapping its tensors."""
    try:
        with open(path, "rb") as handle:
            (length,) = struct.unpack("<Q", handle.read(8))
            if length > _MAX_HEADER:
                return None
            metadata = json.loads(handle.read(length)).get("__metadata__") or {}
        return json.loads(metadata.get("meta", "{}")).get("run_id")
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
