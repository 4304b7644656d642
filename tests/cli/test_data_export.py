"""`fedcdl data export --format aioz`: real PNG and npz files, read back by the importer."""

from __future__ import annotations

import os

import numpy as np
import pytest
from typer.testing import CliRunner

from fedcdl.cli.app import app
from fedcdl.learn.data import open_dataset, synthesize

runner = CliRunner()


@pytest.fixture(scope="module")
def cache_200(tmp_path_factory):
    """11 silos (gaia) of 200x200 frames, with held-out frames so the split matters."""
    return synthesize(tmp_path_factory.mktemp("src") / "cache", silos=11, per_silo=6, seed=3, image_size=200,
                      test_size=9, val_fraction=0.5)


def _import(root, out, val_fraction):
    result = runner.invoke(app, ["data", "import", "--format", "aioz", "--root", str(root), "--network", "gaia",
                                 "--out", str(out), "--val-fraction", str(val_fraction), "--own-test-fraction", "0"])
    assert result.exit_code == 0, result.output
    return open_dataset(out)


def test_export_then_import_round_trips(cache_200, tmp_path):
    result = runner.invoke(app, ["data", "export", str(cache_200), "--format", "aioz", "--out", str(tmp_path / "aioz")])
    assert result.exit_code == 0, result.output
    network_dir = tmp_path / "aioz" / "synthetic" / "gaia"
    source = open_dataset(cache_200)
    frames = [len(source.train(silo).labels) + len(source.val(silo).labels) for silo in range(11)]
    with np.load(network_dir / "train" / "4.npz", allow_pickle=False) as archive:
        assert sorted(archive.files) == ["file_names", "ground_truths"]
        assert archive["ground_truths"].dtype == np.float32 and len(archive["file_names"]) == frames[4]
        assert (tmp_path / "aioz" / str(archive["file_names"][0])).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with np.load(network_dir / "train" / "train.npz", allow_pickle=False) as archive:
        assert len(archive["file_names"]) == sum(frames) == 11 * 9  # quantity skew moves frames, keeps the total

    whole = _import(tmp_path / "aioz", tmp_path / "back0", 0.0)
    assert whole.test().images.tobytes() == source.test().images.tobytes()
    assert whole.test().labels.tobytes() == source.test().labels.tobytes()
    for silo in range(11):  # with no validation split a silo's frames come back in order: train, then val
        expected = np.concatenate([source.train(silo).images, source.val(silo).images])
        assert whole.train(silo).images.tobytes() == expected.tobytes()
        assert np.array_equal(whole.train(silo).labels,
                              np.concatenate([source.train(silo).labels, source.val(silo).labels]))

    split = _import(tmp_path / "aioz", tmp_path / "back1", 0.3)
    assert split.test().images.tobytes() == source.test().images.tobytes()
    for silo in range(11):  # the importer's own split: train + val are the silo's frames, none lost or added
        exported = {frame.tobytes() for frame in np.concatenate([source.train(silo).images, source.val(silo).images])}
        kept = [frame.tobytes() for frame in split.train(silo).images]
        held = [frame.tobytes() for frame in split.val(silo).images]
        assert 0 < len(held) < len(kept) and len(kept) + len(held) == frames[silo] and set(kept) | set(held) == exported


def test_export_bad_input_gets_one_clear_line(cache_200, tmp_path):
    missing = runner.invoke(app, ["data", "export", str(tmp_path / "nope"), "--format", "aioz",
                                  "--out", str(tmp_path / "o1")])
    assert missing.exit_code == 2 and "nope" in missing.output and "manifest.json" in missing.output
    assert len(missing.output.strip().splitlines()) == 1

    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("x")
    result = runner.invoke(app, ["data", "export", str(cache_200), "--format", "aioz", "--out", str(busy)])
    assert result.exit_code == 2 and "not an empty folder" in result.output
    assert len(result.output.strip().splitlines()) == 1 and sorted(os.listdir(busy)) == ["keep.txt"]

    empty = tmp_path / "empty"
    empty.mkdir()
    assert runner.invoke(app, ["data", "export", str(cache_200), "--format", "aioz", "--out", str(empty)]).exit_code == 0
    assert (empty / "synthetic" / "gaia" / "test" / "test.npz").is_file()

    small = synthesize(tmp_path / "small", silos=11, per_silo=2, image_size=64, test_size=2, val_fraction=0.0)
    result = runner.invoke(app, ["data", "export", str(small), "--format", "aioz", "--out", str(tmp_path / "o2")])
    assert result.exit_code == 2 and "64x64" in result.output and not (tmp_path / "o2").exists()


def test_export_where_no_folder_can_be_made_fails_cleanly(cache_200, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    result = runner.invoke(app, ["data", "export", str(cache_200), "--format", "aioz",
                                 "--out", str(blocker / "sub" / "out")])
    assert result.exit_code == 2 and "is a file, not a folder" in result.output
    assert len(result.output.strip().splitlines()) == 1 and blocker.read_text() == "x"
