"""Atomic writes: readable modes, explicit modes kept, nothing left behind on failure."""

from __future__ import annotations

import os
import stat

import pytest

from fedcdl.runtime.storage import atomic_write_bytes, atomic_write_text


def test_default_mode_follows_the_umask_and_an_explicit_mode_is_kept(tmp_path):
    old = os.umask(0o022)
    try:
        path = atomic_write_text(tmp_path / "summary.json", "{}")
        assert stat.S_IMODE(path.stat().st_mode) == 0o644
        secret = atomic_write_bytes(tmp_path / "secret", b"k" * 32, mode=0o600)
        assert stat.S_IMODE(secret.stat().st_mode) == 0o600
    finally:
        os.umask(old)
    assert path.read_text() == "{}" and secret.read_bytes() == b"k" * 32


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = atomic_write_text(tmp_path / "records.jsonl", "old\n")
    with pytest.raises(TypeError):
        atomic_write_bytes(path, "not bytes")  # type: ignore[arg-type]
    assert path.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["records.jsonl"]
