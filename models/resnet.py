"""A compact ResNet-18 / ResNet-50 in plain torch (torchvision is not a dependency).

Used as the patch encoder of the E2E baselines (the VertiCoder paper's "ResNet-18 with one input
channel"). The architecture follows He et al. 2016 exactly (7x7/2 stem, 3x3/2 max-pool, four stages,
global average pool, no classifier); ``width`` scales every stage's channels (64 = the paper size,
11.17 M parameters for ResNet-18 with one input channel). The shipped E2E default uses ``width=16``
(0.70 M parameters) so that the shipped weights stay small (2.2 MB per E2E model in fp16) and train
on 2 CPU cores.

On a 40 x 40 patch the spatial sizes are 40 -> 20 (stem) -> 10 (pool) -> 10 -> 5 -> 3 -> 2 -> 1.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

_BLOCKS = {18: ("basic", (2, 2, 2, 2)), 34: ("basic", (3, 4, 6, 3)), 50: ("bottleneck", (3, 4, 6, 3))}


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, planes: int, stride: int) -> None:
        super().__init__()
        cout = planes * self.expansion
        self.body = nn.Sequential(
            nn.Conv2d(cin, planes, 3, stride, 1, bias=False),
            nn.BatchNorm2d(planes),
            nn.ReLU(inplace=True),
            nn.Conv2d(planes, cout, 3, 1, 1, bias=False),
            nn.BatchNorm2d(cout),
        )
        self.skip = _shortcut(cin, cout, stride)

    def forward(self, x: Tensor) -> Tensor:
        return torch.relu(self.body(x) + self.skip(x))


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin: int, planes: int, stride: int) -> None:
        super().__init__()
        cout = planes * self.expansion
        self.body = nn.Sequential(
            nn.Conv2d(cin, planes, 1, bias=False),
            nn.BatchNorm2d(planes),
            nn.ReLU(inplace=True),
            nn.Conv2d(planes, planes, 3, stride, 1, bias=False),
            nn.BatchNorm2d(planes),
            nn.ReLU(inplace=True),
            nn.Conv2d(planes, cout, 1, bias=False),
            nn.BatchNorm2d(cout),
        )
        self.skip = _shortcut(cin, cout, stride)

    def forward(self, x: Tensor) -> Tensor:
        return torch.relu(self.body(x) + self.skip(x))


def _shortcut(cin: int, cout: int, stride: int) -> nn.Module:
    if stride == 1 and cin == cout:
        return nn.Identity()
    return nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))


class ResNet(nn.Module):
    """ResNet feature extractor: (B, in_channels, H, W) -> (B, out_features).

    ``depth`` in {18, 34, 50}; ``width`` = channels of the first stage (64 in the paper);
    ``out_features`` = 8 * width (basic blocks) or 32 * width (bottlenecks).
    """

    def __init__(self, depth: int = 18, in_channels: int = 1, width: int = 64) -> None:
        super().__init__()
        if depth not in _BLOCKS:
            raise ValueError(f"ResNet depth must be one of {sorted(_BLOCKS)}, got {depth!r}")
        if int(width) < 1 or int(in_channels) < 1:
            raise ValueError(f"ResNet width and in_channels must be >= 1, got {width!r}, {in_channels!r}")
        kind, counts = _BLOCKS[depth]
        block = BasicBlock if kind == "basic" else Bottleneck
        self.depth, self.width, self.in_channels = int(depth), int(width), int(in_channels)
        layers: list[nn.Module] = [
            nn.Conv2d(in_channels, width, 7, 2, 3, bias=False),
            nn.BatchNorm2d(width),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        ]
        cin = width
        for stage, n in enumerate(counts):
            planes = width * 2**stage
            for i in range(n):
                layers.append(block(cin, planes, 2 if (i == 0 and stage > 0) else 1))
                cin = planes * block.expansion
        self.features = nn.Sequential(*layers)
        self.out_features = cin
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: Tensor) -> Tensor:
        if x.ndim != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"ResNet expects (B, {self.in_channels}, H, W), got {tuple(x.shape)}")
        return self.features(x).mean(dim=(-2, -1))
