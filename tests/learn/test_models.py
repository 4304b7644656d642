import pytest
import torch

from fedcdl.learn.learner import LocalLearner, exchanged_names
from fedcdl.runtime.settings import RunConfig
from fedcdl.learn.models import build_model, count_parameters
from fedcdl.learn.models.dronet import DroNet, FADNet, trunk_sizes


def test_dronet_has_the_papers_parameter_count():
    assert count_parameters(DroNet(200)) == 314_657


def test_siamese_of_two_resnet8_has_629314_parameters(toy):
    cfg = RunConfig(algo="cdl").validate()
    learner = LocalLearner(cfg, toy(8, 200), image_size=200)
    assert learner.parameter_count() == 629_314
    assert learner.sub_network is not None and learner.sub_network is not learner.backbone


def test_fadnet_count_is_documented_figure():
    assert count_parameters(FADNet(200)) == 331_425


def test_trunk_geometry_at_200_gives_6272_features():
    assert trunk_sizes(200) == [100, 49, 25, 13, 7]
    assert DroNet(200).feature_size == 6272


@pytest.mark.parametrize("name", ["dronet", "fadnet"])
def test_models_take_uint8_and_return_one_steering_value(name):
    model = build_model(name, 64)
    out = model(torch.zeros(3, 1, 64, 64, dtype=torch.uint8))
    assert out.shape == (3,)


def test_exchanged_state_is_parameters_and_bn_statistics():
    names = exchanged_names(DroNet(64))
    assert any(n.endswith("running_mean") for n in names)
    assert any(n.endswith("running_var") for n in names)
    assert not any(n.endswith("num_batches_tracked") for n in names)
    bn_floats = sum(v.numel() for n, v in DroNet(200).state_dict().items() if "running" in n)
    assert bn_floats == 704


def test_unknown_model_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown model"):
        build_model("resnet9000")


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_is_finite_finds_one_bad_value_in_a_channels_last_weight_or_a_buffer_of_the_sub_network(toy, bad):
    cfg = RunConfig(algo="cdl").validate()
    learner = LocalLearner(cfg, toy(8, 32), image_size=32)
    assert learner.is_finite()
    conv = next(v for v in learner.backbone.state_dict().values() if v.dim() == 4 and v.shape[1] > 1)
    assert conv.is_contiguous(memory_format=torch.channels_last) and not conv.is_contiguous()
    buffer = next(v for n, v in learner.sub_network.state_dict().items() if n.endswith("running_var"))
    for tensor in (conv, buffer):
        index = tuple(size - 1 for size in tensor.shape)  # the last element, wherever its memory lies
        with torch.no_grad():
            old = tensor[index].item()
            tensor[index] = bad
            assert not learner.is_finite(), (tuple(tensor.shape), bad)
            tensor[index] = old
        assert learner.is_finite()
