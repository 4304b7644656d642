"""The test helpers' own contract: records() fails on a damaged record unless told otherwise."""

from __future__ import annotations

import json

import pytest

from runs_support import records


def _write(tmp_path, text: str):
    (tmp_path / "records").mkdir(exist_ok=True)
    (tmp_path / "records" / "silo-0.jsonl").write_text(text)


def test_records_are_strict_and_tolerate_only_a_torn_last_line_when_asked(tmp_path):
    rows = [json.dumps({"round": k}) for k in range(3)]
    _write(tmp_path, "\n".join(rows) + "\n")
    assert [r["round"] for r in records(tmp_path, "silo-0")] == [0, 1, 2]
    _write(tmp_path, "\n".join(rows) + "\n" + '{"round": 3, "lo')  # a line being written
    with pytest.raises(AssertionError, match="no newline"):
        records(tmp_path, "silo-0")
    assert [r["round"] for r in records(tmp_path, "silo-0", torn_last_ok=True)] == [0, 1, 2]
    _write(tmp_path, rows[0] + "\n" + '{"round": 1, "lo' + "\n" + rows[2] + "\n")  # damage mid-file
    for torn_last_ok in (False, True):
        with pytest.raises(json.JSONDecodeError):
            records(tmp_path, "silo-0", torn_last_ok=torn_last_ok)
    assert records(tmp_path, "silo-9") == []
