"""VGG-16 (Simonyan & Zisserman, ICLR 2015, configuration D) as a one-output steering regressor.

Thirteen 3x3 convolutions (padding 1, with bias, ReLU) in five blocks of 64-64 | 128-128 |
256-256-256 | 512-512-512 | 512-512-512 channels, each block closed by a 2x2/2 max-pool;
the configuration has no BatchNorm and none is added. The 1000-way ImageNet classifier
(7x7x512 -> 4096 -> 4096 -> 1000, 123.6M parameters) is replaced by global average pooling,
dropout 0.5 and Linear(512, 1). The stem takes the single gray channel directly.

Parameter count at any input size: 14,713,536 for the convolutions + 513 for the head =
14,714,049. The CDL paper's Table II lists 7,501,587 for "VGG-16", a figure it shares with
the FADNet paper and, to two digits (7.5e6), with DroNet's (Loquercio et al., RA-L 2018)
Table I, none of which publishes the layer table behind it. It cannot be the configuration
D network: its convolutions alone hold 14.7M parameters whatever the input channels or the
head. No principled variant we tried reaches it exactly (half or quarter channel widths,
1- or 3-channel stems, with or without BatchNorm, the stack truncated after block 4, which
gives 7,635,264 with a 3-channel stem before any head, or fully connected heads of common
widths on the 6x6 grid a 200x200 frame leaves), so this module keeps the faithful
configuration D and reports its own count beside the paper's.

200x200 frames end on a 6x6 grid before the pool, 64x64 on 2x2; at least 32 pixels are
needed for the five pools.
"""

from __future__ import annotations

import torch
from torch import nn

from fedcdl.learn.models.dronet import check_image_size, normalise

VGG16_PARAMS_PAPER = 7_501_587

# Configuration D: channel counts, "M" = 2x2/2 max-pool.
CONFIG_D: tuple[int | str, ...] = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M",
                                   512, 512, 512, "M", 512, 512, 512, "M")


class VGG16(nn.Module):
    """VGG-16 steering regressor; ``forward`` takes uint8 (B,1,H,W) and returns (B,)."""

    def __init__(self, image_size: int = 200, dropout: float = 0.5) -> None:
        super().__init__()
        self.image_size = check_image_size(image_size, 32)
        layers: list[nn.Module] = []
        channels = 1
        for v in CONFIG_D:
            if v == "M":
                layers.append(nn.MaxPool2d(2, stride=2))
            else:
                assert isinstance(v, int)
                conv = nn.Conv2d(channels, v, 3, padding=1)
                nn.init.kaiming_normal_(conv.weight, mode="fan_out", nonlinearity="relu")
                nn.init.zeros_(conv.bias)
                layers += [conv, nn.ReLU(inplace=True)]
                channels = v
        self.features = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.dropout = nn.Dropout(dropout)
        self.head = nn.Linear(channels, 1)
        nn.init.normal_(self.head.weight, 0.0, 0.01)
        nn.init.zeros_(self.head.bias)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = torch.flatten(self.pool(self.features(normalise(images))), 1)
        return self.head(self.dropout(x)).squeeze(1)
