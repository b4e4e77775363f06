"""The detector in plain ``torch.nn`` (a reference for tests and benchmarks; needs torch)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from mvpose_jax.detector.model import ARCHITECTURES
from mvpose_jax.skeleton import NUM_JOINTS


def _conv(cin, cout, k, stride=1, dilation=1):
    return nn.Conv2d(
        cin, cout, k, stride, padding=dilation * (k - 1) // 2, dilation=dilation, bias=False
    )


class TorchBasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin, planes, stride=1, first_dilation=1, dilation=1):
        super().__init__()
        self.conv1 = _conv(cin, planes, 3, stride, first_dilation)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = _conv(planes, planes, 3, 1, dilation)
        self.bn2 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or cin != planes:
            self.downsample = nn.Sequential(_conv(cin, planes, 1, stride), nn.BatchNorm2d(planes))

    def forward(self, x):
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        if self.downsample is not None:
            x = self.downsample(x)
        return self.relu(x + y)


class TorchBottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin, planes, stride=1, first_dilation=1, dilation=1):
        super().__init__()
        cout = planes * 4
        self.conv1 = _conv(cin, planes, 1)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = _conv(planes, planes, 3, stride, first_dilation)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = _conv(planes, cout, 1)
        self.bn3 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(_conv(cin, cout, 1, stride), nn.BatchNorm2d(cout))

    def forward(self, x):
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        if self.downsample is not None:
            x = self.downsample(x)
        return self.relu(x + y)


class TorchResNetDetector(nn.Module):
    """torch twin of :class:`mvpose_jax.detector.model.ResNetDetector` (output stride 8).

    ``forward`` takes (B, C, H, W) and returns part logits (B, J, ceil(H/8), ceil(W/8)).
    """

    def __init__(
        self,
        stage_sizes: Sequence[int],
        block: str = "basic",
        in_channels: int = 4,
        width: int = 64,
        num_joints: int = NUM_JOINTS,
    ):
        super().__init__()
        blk = TorchBasicBlock if block == "basic" else TorchBottleneck
        self.conv1 = _conv(in_channels, width, 7, 2)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin, prev = width, 1
        for k, (n, stride, dil) in enumerate(zip(stage_sizes, (1, 2, 1, 1), (1, 1, 2, 4))):
            planes = width * 2**k
            layers = []
            for i in range(n):
                layers.append(
                    blk(cin, planes, stride if i == 0 else 1, prev if i == 0 else dil, dil)
                )
                cin = planes * blk.expansion
            prev = dil
            setattr(self, f"layer{k + 1}", nn.Sequential(*layers))
        self.head = nn.Conv2d(cin, num_joints, 1)

    def forward(self, x):
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.head(x)


def torch_detector(arch: str, in_channels: int = 4, width: int = 64) -> TorchResNetDetector:
    """The torch twin of ``create_detector`` for an architecture name."""
    stages, block = ARCHITECTURES[arch]
    return TorchResNetDetector(stages, block, in_channels, width)


def copy_head(torch_model: TorchResNetDetector, flax_model) -> None:
    """Copies the part head of a flax detector into the torch twin (for equality checks)."""
    k = np.asarray(flax_model.head.kernel[...])  # (1, 1, I, O)
    with torch.no_grad():
        torch_model.head.weight.copy_(torch.from_numpy(np.transpose(k, (3, 2, 0, 1)).copy()))
        torch_model.head.bias.copy_(torch.from_numpy(np.array(flax_model.head.bias[...])))
