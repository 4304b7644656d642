"""Inception-V3 (Szegedy et al., "Rethinking the Inception Architecture", CVPR 2016) as a
one-output steering regressor.

Layout as the paper's Table 1 in the form of the widely used public implementation: stem
conv3x3/2 (32) -> conv3x3 (32) -> conv3x3 pad 1 (64) -> maxpool3/2 -> conv1x1 (80) ->
conv3x3 (192) -> maxpool3/2; three 35x35 modules (Figure 5, pool branch 32/64/64), a grid
reduction (384 + 96 + pool), four 17x17 modules with factorised 1x7/7x1 convolutions
(Figure 6, 128/160/160/192 inner channels), a second grid reduction (320 + 192 + pool) and
two 8x8 modules with expanded 1x3/3x1 filter banks (Figure 7), giving 2048 channels;
global average pooling, dropout 0.5, Linear(2048, 1). Every conv is bias-free and followed
by BatchNorm (eps 1e-3) and ReLU. The auxiliary classifier is left out: it only serves as a
training regulariser for 1000-way classification and has no place in a steering head.

Parameter count: with the stem kept at three input channels (the gray frame, scaled to
[0, 1], is repeated to three channels inside the model) this has 21,785,568 feature
parameters + 2,049 for the head = 21,787,617, exactly the CDL paper's Table II figure (BN
affine weights included, running statistics are buffers). A one-channel stem would have
576 fewer.

Input size: the unpadded stem and the two stride-2 reductions need at least 75x75 pixels
(75 -> ... -> 1x1 at the 8x8 stage). Smaller frames (the tests use 64) are bilinearly
resized up to 75 on the short side inside ``forward``; 200x200 runs natively, ending on a
4x4 grid before the pool. The parameters do not depend on the input size.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from fedcdl.learn.models.dronet import check_image_size, normalise

INCEPTION_V3_PARAMS_PAPER = 21_787_617
MIN_INPUT = 75


class ConvBN(nn.Module):
    """Bias-free conv -> BatchNorm (eps 1e-3) -> ReLU."""

    def __init__(self, in_channels: int, out_channels: int, kernel: int | tuple[int, int],
                 stride: int = 1, padding: int | tuple[int, int] = 0) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel, stride=stride, padding=padding, bias=False)
        self.bn = nn.BatchNorm2d(out_channels, eps=1e-3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.bn(self.conv(x)))


def _avg_pool(x: torch.Tensor) -> torch.Tensor:
    return F.avg_pool2d(x, 3, stride=1, padding=1)


class Block35(nn.Module):
    """35x35 module (paper Fig. 5, 5x5 kept as in the reference code): 1x1 | 1x1-5x5 |
    1x1-3x3-3x3 | avgpool-1x1. Output 224 + pool_channels."""

    def __init__(self, in_channels: int, pool_channels: int) -> None:
        super().__init__()
        self.b1 = ConvBN(in_channels, 64, 1)
        self.b5 = nn.Sequential(ConvBN(in_channels, 48, 1), ConvBN(48, 64, 5, padding=2))
        self.b3 = nn.Sequential(ConvBN(in_channels, 64, 1), ConvBN(64, 96, 3, padding=1),
                                ConvBN(96, 96, 3, padding=1))
        self.pool = ConvBN(in_channels, pool_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.b1(x), self.b5(x), self.b3(x), self.pool(_avg_pool(x))], 1)


class Reduction35(nn.Module):
    """35 -> 17 grid reduction: 3x3/2 (384) | 1x1-3x3-3x3/2 (96) | maxpool3/2."""

    def __init__(self, in_channels: int) -> None:
        super().__init__()
        self.b3 = ConvBN(in_channels, 384, 3, stride=2)
        self.b3dbl = nn.Sequential(ConvBN(in_channels, 64, 1), ConvBN(64, 96, 3, padding=1),
                                   ConvBN(96, 96, 3, stride=2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.b3(x), self.b3dbl(x), F.max_pool2d(x, 3, stride=2)], 1)


class Block17(nn.Module):
    """17x17 module (paper Fig. 6, n = 7): 1x1 | 1x1-1x7-7x1 | 1x1-7x1-1x7-7x1-1x7 |
    avgpool-1x1, each branch 192 wide; 768 channels out."""

    def __init__(self, in_channels: int, inner: int) -> None:
        super().__init__()
        self.b1 = ConvBN(in_channels, 192, 1)
        self.b7 = nn.Sequential(ConvBN(in_channels, inner, 1), ConvBN(inner, inner, (1, 7), padding=(0, 3)),
                                ConvBN(inner, 192, (7, 1), padding=(3, 0)))
        self.b7dbl = nn.Sequential(
            ConvBN(in_channels, inner, 1),
            ConvBN(inner, inner, (7, 1), padding=(3, 0)), ConvBN(inner, inner, (1, 7), padding=(0, 3)),
            ConvBN(inner, inner, (7, 1), padding=(3, 0)), ConvBN(inner, 192, (1, 7), padding=(0, 3)),
        )
        self.pool = ConvBN(in_channels, 192, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.b1(x), self.b7(x), self.b7dbl(x), self.pool(_avg_pool(x))], 1)


class Reduction17(nn.Module):
    """17 -> 8 grid reduction: 1x1-3x3/2 (320) | 1x1-1x7-7x1-3x3/2 (192) | maxpool3/2."""

    def __init__(self, in_channels: int) -> None:
        super().__init__()
        self.b3 = nn.Sequential(ConvBN(in_channels, 192, 1), ConvBN(192, 320, 3, stride=2))
        self.b7x3 = nn.Sequential(ConvBN(in_channels, 192, 1), ConvBN(192, 192, (1, 7), padding=(0, 3)),
                                  ConvBN(192, 192, (7, 1), padding=(3, 0)), ConvBN(192, 192, 3, stride=2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.b3(x), self.b7x3(x), F.max_pool2d(x, 3, stride=2)], 1)


class Block8(nn.Module):
    """8x8 module with expanded filter banks (paper Fig. 7): 1x1 (320) | 1x1 (384) -> [1x3, 3x1]
    | 1x1 (448) -> 3x3 (384) -> [1x3, 3x1] | avgpool-1x1 (192); 2048 channels out."""

    def __init__(self, in_channels: int) -> None:
        super().__init__()
        self.b1 = ConvBN(in_channels, 320, 1)
        self.b3_in = ConvBN(in_channels, 384, 1)
        self.b3_a = ConvBN(384, 384, (1, 3), padding=(0, 1))
        self.b3_b = ConvBN(384, 384, (3, 1), padding=(1, 0))
        self.dbl_in = nn.Sequential(ConvBN(in_channels, 448, 1), ConvBN(448, 384, 3, padding=1))
        self.dbl_a = ConvBN(384, 384, (1, 3), padding=(0, 1))
        self.dbl_b = ConvBN(384, 384, (3, 1), padding=(1, 0))
        self.pool = ConvBN(in_channels, 192, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b3 = self.b3_in(x)
        dbl = self.dbl_in(x)
        return torch.cat([self.b1(x), self.b3_a(b3), self.b3_b(b3), self.dbl_a(dbl), self.dbl_b(dbl),
                          self.pool(_avg_pool(x))], 1)


class InceptionV3(nn.Module):
    """Inception-V3 steering regressor; ``forward`` takes uint8 (B,1,H,W) and returns (B,)."""

    def __init__(self, image_size: int = 200, dropout: float = 0.5) -> None:
        super().__init__()
        self.image_size = check_image_size(image_size, 16)
        self.stem = nn.Sequential(
            ConvBN(3, 32, 3, stride=2), ConvBN(32, 32, 3), ConvBN(32, 64, 3, padding=1),
            nn.MaxPool2d(3, stride=2),
            ConvBN(64, 80, 1), ConvBN(80, 192, 3),
            nn.MaxPool2d(3, stride=2),
        )
        self.blocks = nn.Sequential(
            Block35(192, 32), Block35(256, 64), Block35(288, 64),
            Reduction35(288),
            Block17(768, 128), Block17(768, 160), Block17(768, 160), Block17(768, 192),
            Reduction17(768),
            Block8(1280), Block8(2048),
        )
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.dropout = nn.Dropout(dropout)
        self.head = nn.Linear(2048, 1)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_in", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.head.weight, 0.0, 0.01)
        nn.init.zeros_(self.head.bias)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = normalise(images)
        h, w = x.shape[-2:]
        if min(h, w) < MIN_INPUT:
            scale = MIN_INPUT / min(h, w)
            size = (max(MIN_INPUT, round(h * scale)), max(MIN_INPUT, round(w * scale)))
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
        x = x.expand(-1, 3, -1, -1)  # gray -> 3 identical channels for the 3-channel stem
        x = torch.flatten(self.pool(self.blocks(self.stem(x))), 1)
        return self.head(self.dropout(x)).squeeze(1)
