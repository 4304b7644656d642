"""The model-recipe switches of the parity study: each one does what it says, and only that."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from fedcdl.launch.engine import run_memory
from fedcdl.runtime.rundir import RunDir
from fedcdl.runtime.settings import ConfigError, RunConfig, TrainConfig
from fedcdl.learn.learner import LocalLearner, init_model, model_recipe, round_labels
from fedcdl.learn.models import build_model, count_parameters
from fedcdl.learn.models.dronet import REFERENCE_RECIPE, Recipe, SameConv2d, normalise


@pytest.mark.parametrize("recipe", [Recipe(), REFERENCE_RECIPE, Recipe(conv_padding="same")])
def test_every_recipe_keeps_names_shapes_and_the_parameter_count(recipe):
    model = build_model("dronet", 200, recipe)
    assert count_parameters(model) == 314_657
    reference_shapes = {k: tuple(v.shape) for k, v in build_model("dronet", 200).state_dict().items()}
    assert {k: tuple(v.shape) for k, v in model.state_dict().items()} == reference_shapes
    assert model(torch.zeros(2, 1, 200, 200, dtype=torch.uint8)).shape == (2,)


def test_same_padding_puts_the_odd_pixel_last():
    torch.manual_seed(0)
    conv = SameConv2d(1, 2, 5, stride=2, padding=0)
    x = torch.randn(1, 1, 200, 200)
    expected = F.conv2d(F.pad(x, [1, 2, 1, 2]), conv.weight, conv.bias, stride=2)  # TF 'same': 3 rows, 1 top 2 bottom
    assert torch.equal(conv(x), expected) and expected.shape[-2:] == (100, 100)
    odd = torch.randn(1, 1, 49, 49)  # an odd input needs symmetric padding: the usual padding=1 conv
    conv3 = SameConv2d(1, 1, 3, stride=2, padding=0)
    assert torch.equal(conv3(odd), F.conv2d(odd, conv3.weight, conv3.bias, stride=2, padding=1))


def test_reference_normalisation_zeroes_the_dark_half():
    pixels = torch.tensor([0, 127, 128, 191, 255], dtype=torch.uint8)
    assert torch.allclose(normalise(pixels, "reference"), torch.tensor([0, 0, 1 / 255, 127 / 255, 1.0]), atol=1e-6)
    assert torch.allclose(normalise(pixels), pixels.float() / 255)


def test_inits_follow_the_recipe():
    zero_head = init_model("dronet", 64, 0, Recipe(conv_init="kaiming", head_init="zero"))
    assert not zero_head.head.weight.any() and not zero_head.stem.bias.any()
    default = init_model("dronet", 64, 0)  # the default: PyTorch's own convolutions (the reference's), a zero head
    assert (Recipe().conv_init, Recipe().head_init) == (TrainConfig().conv_init, TrainConfig().head_init) \
        == ("default", "zero")
    assert not default.head.weight.any() and not default.head.bias.any()
    linear = init_model("dronet", 64, 0, Recipe(head_init="default"))  # nn.Linear's own, the reference's
    bound = 1 / np.sqrt(linear.head.weight.shape[1])
    assert 0 < linear.head.weight.abs().max() <= bound
    for conv in (default.stem, default.stage2.conv1, default.stage3.shortcut):
        bound = 1 / np.sqrt(conv.weight[0].numel())
        assert conv.weight.abs().max() <= bound and conv.bias.abs().max() <= bound and conv.bias.any()
    kaiming = zero_head.stage2.conv1.weight
    assert kaiming.std() > 2 * default.stage2.conv1.weight.std()  # He-normal: sqrt(6) x the uniform's spread


def test_recipe_options_are_validated_and_apply_to_the_resnet_family_only():
    with pytest.raises(ConfigError, match=r"\[train\] input_norm"):
        RunConfig(train=TrainConfig(input_norm="imagenet")).validate()
    with pytest.raises(ConfigError, match=r"\[train\] label_step"):
        RunConfig(train=TrainConfig(label_step=-0.01)).validate()
    with pytest.raises(ValueError, match="no recipe options"):
        build_model("mobilenet_v2", 64, REFERENCE_RECIPE)
    config = RunConfig(train=TrainConfig(input_norm="reference", conv_padding="same", label_step=0.01)).validate()
    assert RunConfig.from_dict(config.to_dict()) == config
    assert model_recipe(config.train) == Recipe(input_norm="reference", conv_padding="same")


def test_label_rounding_is_what_the_learner_trains_on(toy):
    assert np.array_equal(round_labels(np.float32([0.123, -0.456, 0.005]), 0.01), np.float32([0.12, -0.46, 0.0]))
    labels = np.float32([0.1234, 0.5678])
    assert round_labels(labels, 0.0) is labels
    split = toy(16, 32, 0)
    learner = LocalLearner(RunConfig(train=TrainConfig(batch_size=16, label_step=0.01)).validate(), split, 32)
    _, batch_labels = learner._batch()
    assert np.allclose(np.sort(batch_labels.numpy()), np.sort(np.round(split.labels * 100) / 100), atol=1e-7)
    assert not np.allclose(np.sort(split.labels), np.sort(batch_labels.numpy()), atol=1e-4)


def test_the_observer_evaluates_with_the_silos_recipe(tmp_path, toy_dataset):
    """A DFL run's global score is its own model's: rebuilding the observer with the other input
    normalisation would score the same weights differently."""
    ds = toy_dataset(silos=11, per_silo=16, size=32)
    config = RunConfig(run_id="recipe", mode="dfl", algo="plain", topology="gaia", overlay="ring", silos=11, rounds=2,
                       train=TrainConfig(batch_size=8, input_norm="reference", conv_init="default",
                                         head_init="default")).validate()
    run_dir = RunDir(tmp_path / "r").create()
    config.save(run_dir.config)
    summary = run_memory(config, run_dir, dataset=ds)
    from safetensors.numpy import load_file

    from fedcdl.learn.evaluate import evaluate_state

    state = load_file(str(run_dir.global_backbone))
    same = evaluate_state(init_model("dronet", 32, 0, model_recipe(config.train)), state, ds.test())
    other = evaluate_state(init_model("dronet", 32, 0), state, ds.test())
    assert same.rmse == pytest.approx(summary["rmse"], abs=1e-6) and abs(other.rmse - same.rmse) > 1e-6


def test_run_flags_reach_the_run_config(tmp_path, gaia_tiny):
    from typer.testing import CliRunner

    from fedcdl.cli.app import app

    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["run", "--mode", "dfl", "--algo", "plain", "--bus", "memory", "--rounds", "1",
                                      "--batch-size", "4", "--data", str(gaia_tiny), "--out", str(out),
                                      "--input-norm", "reference", "--conv-init", "default", "--head-init", "default",
                                      "--conv-padding", "same", "--label-step", "0.01"])
    assert result.exit_code == 0, result.output
    train = RunConfig.load(out / "config.toml").train
    assert (train.input_norm, train.conv_init, train.head_init, train.conv_padding, train.label_step) == \
        ("reference", "default", "default", "same", 0.01)
    bad = CliRunner().invoke(app, ["run", "--bus", "memory", "--rounds", "1", "--data", str(gaia_tiny),
                                   "--out", str(tmp_path / "bad"), "--input-norm", "imagenet"])
    assert bad.exit_code == 2 and "--input-norm" in bad.output and "'imagenet' is not one of" in bad.output
    assert not (tmp_path / "bad").exists()  # refused before anything was created
