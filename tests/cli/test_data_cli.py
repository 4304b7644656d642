"""`fedcdl data synth | import | inspect` through the typer app."""

from __future__ import annotations

import numpy as np
from typer.testing import CliRunner

from fedcdl.cli.app import app
from fedcdl.learn.data import open_dataset

runner = CliRunner()


def test_synth_then_inspect(tmp_path):
    out = tmp_path / "tiny"
    result = runner.invoke(app, ["data", "synth", "--preset", "tiny", "--silos", "3", "--per-silo", "40",
                                 "--seed", "1", "--heterogeneity", "1", "--out", str(out)])
    assert result.exit_code == 0, result.output
    ds = open_dataset(out)
    assert ds.num_silos == 3 and ds.manifest["seed"] == 1 and ds.manifest["heterogeneity"] == 1.0
    assert sum(ds.manifest["counts"]["train"]) == 120 and len(ds.train(2)) == ds.manifest["counts"]["train"][2]
    result = runner.invoke(app, ["data", "inspect", str(out), "--out", str(tmp_path / "pics"), "--verify"])
    assert result.exit_code == 0, result.output
    assert "non-IID score" in result.output and "steering mean" in result.output
    for axis in ("calibration", "mount", "traffic", "conditions", "label_skew", "quantity", "overall"):
        assert axis in result.output
    for name in ("data_samples.png", "data_histograms.png"):
        assert (tmp_path / "pics" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    again = runner.invoke(app, ["data", "synth", "--preset", "tiny", "--out", str(out)])
    assert again.exit_code != 0 and "exists" in again.output


def test_synth_heterogeneity_flag_and_iid_alias(tmp_path):
    common = ["data", "synth", "--preset", "tiny", "--silos", "2", "--per-silo", "8", "--image-size", "16",
              "--test-size", "4"]
    result = runner.invoke(app, common + ["--iid", "--out", str(tmp_path / "iid")])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, common + ["--heterogeneity", "0", "--out", str(tmp_path / "h0")])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "iid" / "manifest.json").read_bytes() == (tmp_path / "h0" / "manifest.json").read_bytes()
    assert open_dataset(tmp_path / "h0").iid
    result = runner.invoke(app, common + ["--heterogeneity", "1.5", "--out", str(tmp_path / "bad")])
    assert result.exit_code != 0 and not (tmp_path / "bad").exists()
    result = runner.invoke(app, common + ["--iid", "--heterogeneity", "0.5", "--out", str(tmp_path / "bad")])
    assert result.exit_code != 0 and "heterogeneity" in result.output and not (tmp_path / "bad").exists()
    result = runner.invoke(app, common + ["--axes", "mount,weather", "--out", str(tmp_path / "bad")])
    assert result.exit_code != 0 and "weather" in result.output and not (tmp_path / "bad").exists()
    result = runner.invoke(app, common + ["--heterogeneity", "1", "--axes", "mount", "--out", str(tmp_path / "m")])
    assert result.exit_code == 0, result.output
    manifest = open_dataset(tmp_path / "m").manifest
    assert manifest["parameters"]["axes"] == ["mount"] and manifest["counts"]["train"] == [8, 8]


def test_import_bad_input_exits_non_zero_naming_the_file(tmp_path):
    base = tmp_path / "src" / "driving_udacity" / "gaia"
    (base / "train").mkdir(parents=True)
    (base / "test").mkdir()
    for silo in range(11):
        np.savez(base / "train" / f"{silo}.npz", imgs=np.zeros((2, 1, 200, 200), np.uint8),
                 ground_truths=np.zeros(2 if silo != 7 else 3))
    np.savez(base / "test" / "test.npz", imgs=np.zeros((1, 1, 200, 200), np.uint8), ground_truths=np.zeros(1))
    out = tmp_path / "cache"
    result = runner.invoke(app, ["data", "import", "--format", "aioz", "--root", str(tmp_path / "src"),
                                 "--network", "gaia", "--out", str(out)])
    assert result.exit_code != 0
    assert "7.npz" in result.output and "mismatched lengths" in result.output
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["src"]
    np.savez(base / "train" / "7.npz", imgs=np.zeros((2, 1, 200, 200), np.uint8), ground_truths=np.zeros(2))
    result = runner.invoke(app, ["data", "import", "--format", "aioz", "--root", str(tmp_path / "src"),
                                 "--network", "gaia", "--out", str(out), "--val-fraction", "0"])
    assert result.exit_code == 0, result.output
    assert open_dataset(out).manifest["counts"]["train"] == [2] * 11


def test_inspect_of_a_non_cache_fails(tmp_path):
    result = runner.invoke(app, ["data", "inspect", str(tmp_path)])
    assert result.exit_code != 0 and "manifest.json" in result.output
