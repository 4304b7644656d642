"""MobileNet-V2 (Sandler et al., CVPR 2018) as a one-output steering regressor.

Architecture as the paper's Table 2 (width multiplier 1.0): a 3x3/2 stem conv (32), then
seventeen inverted-residual bottlenecks given by (expansion t, channels c, repeats n,
stride s) = (1,16,1,1) (6,24,2,2) (6,32,3,2) (6,64,4,2) (6,96,3,1) (6,160,3,2) (6,320,1,1),
a 1x1 conv to 1280, global average pooling, dropout 0.2 and Linear(1280, 1). Every conv is
bias-free and followed by BatchNorm; ReLU6 everywhere except after the linear projections.

Grayscale input: the uint8 1xHxW frame is scaled to [0, 1] and repeated to three channels
before the stem, so the stem keeps the ImageNet model's 3x3x3x32 shape. That is what makes
the count equal the CDL paper's Table II figure exactly: 2,223,872 feature parameters (BN
affine weights included, running statistics are buffers) + 1,281 for the head =
2,225,153. A one-channel stem would have 576 fewer (2,224,577); repeating a gray channel is
equivalent in function to a one-channel stem whose kernel is the sum of the three.

The network is fully convolutional up to the global pool, so any image size works (the
final grid is ceil(H/32); 200 gives 7x7, 64 gives 2x2).
"""

from __future__ import annotations

import torch
from torch import nn

from fedcdl.learn.models.dronet import check_image_size, normalise

MOBILENET_V2_PARAMS_PAPER = 2_225_153

# (expansion t, output channels c, repeats n, first stride s), Sandler et al. Table 2.
BOTTLENECKS: tuple[tuple[int, int, int, int], ...] = (
    (1, 16, 1, 1),
    (6, 24, 2, 2),
    (6, 32, 3, 2),
    (6, 64, 4, 2),
    (6, 96, 3, 1),
    (6, 160, 3, 2),
    (6, 320, 1, 1),
)


def conv_bn(in_channels: int, out_channels: int, kernel: int, stride: int = 1, groups: int = 1,
            activation: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = [
        nn.Conv2d(in_channels, out_channels, kernel, stride=stride, padding=kernel // 2, groups=groups, bias=False),
        nn.BatchNorm2d(out_channels),
    ]
    if activation:
        layers.append(nn.ReLU6(inplace=True))
    return nn.Sequential(*layers)


class InvertedResidual(nn.Module):
    """1x1 expansion -> 3x3 depthwise (stride s) -> 1x1 linear projection; identity shortcut
    when the stride is 1 and the channel count is unchanged."""

    def __init__(self, in_channels: int, out_channels: int, stride: int, expansion: int) -> None:
        super().__init__()
        hidden = in_channels * expansion
        layers: list[nn.Module] = []
        if expansion != 1:
            layers.append(conv_bn(in_channels, hidden, 1))
        layers.append(conv_bn(hidden, hidden, 3, stride=stride, groups=hidden))
        layers.append(conv_bn(hidden, out_channels, 1, activation=False))
        self.block = nn.Sequential(*layers)
        self.residual = stride == 1 and in_channels == out_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.block(x)
        return x + y if self.residual else y


class MobileNetV2(nn.Module):
    """MobileNet-V2 steering regressor; ``forward`` takes uint8 (B,1,H,W) and returns (B,)."""

    def __init__(self, image_size: int = 200, dropout: float = 0.2) -> None:
        super().__init__()
        self.image_size = check_image_size(image_size, 32)
        layers: list[nn.Module] = [conv_bn(3, 32, 3, stride=2)]
        channels = 32
        for t, c, n, s in BOTTLENECKS:
            for i in range(n):
                layers.append(InvertedResidual(channels, c, s if i == 0 else 1, t))
                channels = c
        layers.append(conv_bn(channels, 1280, 1))
        self.features = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.dropout = nn.Dropout(dropout)
        self.head = nn.Linear(1280, 1)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.head.weight, 0.0, 0.01)
        nn.init.zeros_(self.head.bias)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = normalise(images)
        x = x.expand(-1, 3, -1, -1)  # gray -> 3 identical channels for the 3-channel stem
        x = torch.flatten(self.pool(self.features(x)), 1)
        return self.head(self.dropout(x)).squeeze(1)
