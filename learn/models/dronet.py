"""ResNet-8 "DroNet" steering regressor and FADNet, both on 1xHxW grayscale uint8 input.

DroNet (Loquercio et al., RA-L 2018) with one steering output, as docs/DESIGN.md: conv5x5/2 (32)
-> maxpool3/2 -> three residual stages (32, 64, 128) -> flatten -> ReLU -> dropout 0.5 ->
Linear(., 1). At 200x200 the flattened features are 128x7x7 = 6272 and the model has
314,657 parameters (BN affine weights included, running statistics are buffers).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

DRONET_PARAMS_200 = 314_657
FADNET_PARAMS_PAPER = 317_729

INPUT_NORMS = ("unit", "reference")
CONV_INITS = ("kaiming", "default")
HEAD_INITS = ("zero", "default")
CONV_PADDINGS = ("symmetric", "same")


@dataclass(frozen=True)
class Recipe:
    """How the ResNet-8 family is built; none of it changes a parameter's name or shape.

    The defaults are fedcdl's; ``REFERENCE_RECIPE`` is what the paper's code (aioz-ai/CDL) does:
    - input_norm: "unit" x/255; "reference" ReLU((x/255 - 0.5) / 0.5), pixels below mid-grey become 0.
    - conv_init: "default" PyTorch's own Conv2d init, U(+-1/sqrt(fan_in)) for weights and biases,
      which is the reference's custom init; "kaiming" He-normal weights, zero biases (fedcdl's
      first default: 2.45x wider, the first Adam steps then throw the output far off and 300
      rounds end worse, docs/REFERENCE.md section 6).
    - head_init: "zero" (the untrained model predicts 0; with PyTorch's convolutions it ends
      best: 0.1035 +- 0.0031 RMSE against 0.1307 +- 0.0064 with nn.Linear's own head, 300
      rounds, 3 seeds, docs/REFERENCE.md section 5); "default" nn.Linear's own init, the reference's.
    - conv_padding: "symmetric" (k // 2 on every side); "same" TensorFlow/Keras 'same', the odd
      extra row and column at the bottom/right (at 200x200 only the stem differs).
    """

    input_norm: str = "unit"
    conv_init: str = "default"
    head_init: str = "zero"
    conv_padding: str = "symmetric"

    def __post_init__(self) -> None:
        for name, options in (("input_norm", INPUT_NORMS), ("conv_init", CONV_INITS), ("head_init", HEAD_INITS),
                              ("conv_padding", CONV_PADDINGS)):
            if getattr(self, name) not in options:
                raise ValueError(f"{name}: {getattr(self, name)!r} is not one of {list(options)}")


REFERENCE_RECIPE = Recipe(input_norm="reference", conv_init="default", head_init="default", conv_padding="same")


class SameConv2d(nn.Conv2d):
    """Conv2d with TensorFlow 'same' padding: output ceil(in / stride), the odd pixel padded last."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pads = []
        for size, kernel, stride in zip(reversed(x.shape[-2:]), reversed(self.kernel_size), reversed(self.stride)):
            total = max((-(-size // stride) - 1) * stride + kernel - size, 0)
            pads += [total // 2, total - total // 2]
        return super().forward(F.pad(x, pads))


def conv(in_channels: int, out_channels: int, kernel: int, stride: int, recipe: Recipe) -> nn.Conv2d:
    """One trunk convolution, padded per the recipe (PyTorch's own init; see init_convs)."""
    if recipe.conv_padding == "same":
        return SameConv2d(in_channels, out_channels, kernel, stride=stride, padding=0)
    return nn.Conv2d(in_channels, out_channels, kernel, stride=stride, padding=kernel // 2)


def init_convs(recipe: Recipe, *layers: nn.Conv2d) -> None:
    """Initialise per the recipe, after the layers are built: the RNG is drawn in the order it
    always was, so a seed gives the weights it gave before the recipe existed."""
    if recipe.conv_init == "kaiming":
        for layer in layers:
            nn.init.kaiming_normal_(layer.weight, nonlinearity="relu")
            nn.init.zeros_(layer.bias)


def _stage_out(size: int) -> int:
    """Spatial size after one stride-2 3x3 conv with padding 1."""
    return (size + 2 - 3) // 2 + 1


def check_image_size(image_size: int, minimum: int) -> int:
    """Every model's guard: smaller inputs would shrink to nothing inside the network."""
    if image_size < minimum:
        raise ValueError(f"image_size must be at least {minimum}, got {image_size}")
    return image_size


def trunk_sizes(image_size: int) -> list[int]:
    """Spatial sizes after the stem conv, the max-pool and each of the three stages."""
    check_image_size(image_size, 16)
    stem = (image_size + 4 - 5) // 2 + 1
    pooled = (stem - 3) // 2 + 1
    s1 = _stage_out(pooled)
    s2 = _stage_out(s1)
    s3 = _stage_out(s2)
    return [stem, pooled, s1, s2, s3]


class ResidualStage(nn.Module):
    """BN-ReLU-conv3x3/2-BN-ReLU-conv3x3 with a 1x1/2 shortcut (DroNet's residual block)."""

    def __init__(self, in_channels: int, out_channels: int, recipe: Recipe = Recipe()) -> None:
        super().__init__()
        self.bn1 = nn.BatchNorm2d(in_channels)
        self.conv1 = conv(in_channels, out_channels, 3, 2, recipe)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.conv2 = conv(out_channels, out_channels, 3, 1, recipe)
        self.shortcut = conv(in_channels, out_channels, 1, 2, recipe)
        init_convs(recipe, self.conv1, self.conv2, self.shortcut)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.conv1(torch.relu(self.bn1(x)))
        y = self.conv2(torch.relu(self.bn2(y)))
        return y + self.shortcut(x)


def normalise(images: torch.Tensor, input_norm: str = "unit") -> torch.Tensor:
    """uint8 [0, 255] -> float [0, 1] (see Recipe.input_norm); float input is taken as already normalised."""
    if images.dtype != torch.uint8:
        return images
    if input_norm == "reference":
        return torch.relu(images.float().mul_(2.0 / 255.0).sub_(1.0))
    return images.float().mul_(1.0 / 255.0)


class DroNet(nn.Module):
    """ResNet-8 steering regressor; ``forward`` returns shape (batch,) raw steering."""

    def __init__(self, image_size: int = 200, dropout: float = 0.5, recipe: Recipe = Recipe()) -> None:
        super().__init__()
        self.image_size = image_size
        self.recipe = recipe
        sizes = trunk_sizes(image_size)
        self.stem = conv(1, 32, 5, 2, recipe)
        init_convs(recipe, self.stem)
        self.pool = nn.MaxPool2d(3, stride=2)
        self.stage1 = ResidualStage(32, 32, recipe)
        self.stage2 = ResidualStage(32, 64, recipe)
        self.stage3 = ResidualStage(64, 128, recipe)
        self.feature_size = 128 * sizes[-1] * sizes[-1]
        self.dropout = nn.Dropout(dropout)
        self.head = nn.Linear(self.feature_size, 1)
        if recipe.head_init == "zero":
            # Zero-initialised regression head: the untrained model predicts 0 (straight ahead)
            # instead of outputs of several units from 6272 un-normalised features; measured here
            # it reaches the Constant baseline in ~20 steps instead of ~60 (CLL, 200x200, batch 32).
            nn.init.zeros_(self.head.weight)
            nn.init.zeros_(self.head.bias)

    def features(self, images: torch.Tensor) -> torch.Tensor:
        x = self.pool(self.stem(normalise(images, self.recipe.input_norm)))
        return self.stage3(self.stage2(self.stage1(x)))

    def forward_with_representation(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(steering, z): z is the flattened, rectified feature vector the head reads (before
        dropout), the representation CDL's ``cdl_on = "features"`` and MOON compare."""
        z = torch.relu(torch.flatten(self.features(images), 1))
        return self.head(self.dropout(z)).squeeze(1), z

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.forward_with_representation(images)[0]


class FADNet(DroNet):
    """FADNet (Nguyen et al., ICRA 2022): the ResNet-8 trunk plus three support branches.

    Each branch is a strided 1x1 convolution that carries the stem, stage-1 and stage-2
    features to the trunk's final 128-channel grid, where they are summed with the trunk
    output before the head (the paper's accumulated shortcuts feeding the regressor).
    At 200x200 this has 331,425 parameters; the paper reports 317,729 without a layer
    table, and none of the released code versions matches that figure.
    """

    def __init__(self, image_size: int = 200, dropout: float = 0.5, recipe: Recipe = Recipe()) -> None:
        super().__init__(image_size, dropout, recipe)
        stem, pooled, s1, s2, s3 = trunk_sizes(image_size)
        self.support_stem = nn.Conv2d(32, 128, 1, stride=_stride_to(pooled, s3))
        self.support_stage1 = nn.Conv2d(32, 128, 1, stride=_stride_to(s1, s3))
        self.support_stage2 = nn.Conv2d(64, 128, 1, stride=_stride_to(s2, s3))
        self._target = s3

    def features(self, images: torch.Tensor) -> torch.Tensor:
        x0 = self.pool(self.stem(normalise(images, self.recipe.input_norm)))
        x1 = self.stage1(x0)
        x2 = self.stage2(x1)
        x3 = self.stage3(x2)
        support = (self._fit(self.support_stem(x0)) + self._fit(self.support_stage1(x1))
                   + self._fit(self.support_stage2(x2)))
        return x3 + support

    def _fit(self, x: torch.Tensor) -> torch.Tensor:
        return x[..., : self._target, : self._target]


def _stride_to(size: int, target: int) -> int:
    """Smallest stride that takes a ``size`` grid to at most ``target`` cells under a 1x1 conv."""
    stride = 1
    while (size - 1) // stride + 1 > target:
        stride += 1
    return stride
