import json
import os

import pytest

from fedcdl.runtime.records import JsonlTail, JsonlWriter, truncate_records


def test_a_tail_gives_each_appended_row_once_and_waits_for_a_line_still_being_written(tmp_path):
    path = tmp_path / "coordinator.jsonl"
    tail = JsonlTail(path)
    assert tail.new_rows() == []  # not written yet
    writer = JsonlWriter(path, truncate=True)
    writer.write({"round": 0})
    writer.write({"round": 1})
    assert [r["round"] for r in tail.new_rows()] == [0, 1]
    assert tail.new_rows() == []
    with open(path, "a") as handle:  # another process mid-write: half a line
        handle.write('{"round": 2, "rm')
    assert tail.new_rows() == []
    with open(path, "a") as handle:
        handle.write('se": 0.5}\n')
    assert tail.new_rows() == [{"round": 2, "rmse": 0.5}]
    writer.close()


def test_a_tail_of_a_replaced_file_skips_the_rows_it_gave_and_names_a_bad_line(tmp_path):
    path = tmp_path / "coordinator.jsonl"
    path.write_text("".join(json.dumps({"round": k}) + "\n" for k in range(4)))
    tail = JsonlTail(path)
    assert len(tail.new_rows()) == 4
    truncate_records(path, 2)  # a resumed server rewrites its records from round 2 (a new file)
    assert tail.new_rows() == []
    with open(path, "a") as handle:
        handle.write("".join(json.dumps({"round": k, "again": True}) + "\n" for k in range(2, 5)))
    assert [r["round"] for r in tail.new_rows()] == [4]  # rounds 2 and 3 were given before
    with open(path, "a") as handle:
        handle.write("not json\n")
    with pytest.raises(ValueError, match=r"coordinator.jsonl:6: not a JSON record"):
        tail.new_rows()
    os.unlink(path)
    assert tail.new_rows() == []
