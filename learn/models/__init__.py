"""Model registry: every entry maps (image_size) -> nn.Module with forward(uint8 images) -> (batch,) steering.

Any registered model can be the backbone (and sub-network) of the CDL Siamese pair.
"""

from __future__ import annotations

from collections.abc import Callable

from torch import nn

from fedcdl.learn.models.dronet import DRONET_PARAMS_200, FADNET_PARAMS_PAPER, DroNet, FADNet, Recipe
from fedcdl.learn.models.inception import INCEPTION_V3_PARAMS_PAPER, InceptionV3
from fedcdl.learn.models.mobilenet import MOBILENET_V2_PARAMS_PAPER, MobileNetV2
from fedcdl.learn.models.vgg import VGG16, VGG16_PARAMS_PAPER

MODELS: dict[str, Callable[[int], nn.Module]] = {
    "dronet": DroNet,
    "fadnet": FADNet,
    "mobilenet_v2": MobileNetV2,
    "vgg16": VGG16,
    "inception_v3": InceptionV3,
}

# Parameter counts the CDL paper's Table II reports, for side-by-side reporting.
PAPER_PARAMS: dict[str, int] = {
    "dronet": DRONET_PARAMS_200,
    "fadnet": FADNET_PARAMS_PAPER,
    "mobilenet_v2": MOBILENET_V2_PARAMS_PAPER,
    "vgg16": VGG16_PARAMS_PAPER,
    "inception_v3": INCEPTION_V3_PARAMS_PAPER,
}


RECIPE_MODELS = ("dronet", "fadnet")
"""Models built from a :class:`Recipe` (input normalisation, init, padding); the others take none."""


def build_model(name: str, image_size: int = 200, recipe: Recipe | None = None) -> nn.Module:
    try:
        factory = MODELS[name]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; choose one of {sorted(MODELS)}") from None
    if name in RECIPE_MODELS:
        return factory(image_size, recipe=recipe or Recipe())
    if recipe is not None and recipe != Recipe():
        raise ValueError(f"model {name!r} has no recipe options ({recipe}); they apply to {list(RECIPE_MODELS)}")
    return factory(image_size)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


__all__ = ["MODELS", "PAPER_PARAMS", "RECIPE_MODELS", "build_model", "count_parameters", "DroNet", "FADNet",
           "Recipe"]
