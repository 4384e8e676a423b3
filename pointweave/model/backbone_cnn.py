"""§3.1 backbone, step 1: the UniMatch CNN giving features at 1/2 and 1/4 resolution."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["ResidualBlock", "CNNEncoder"]


class ResidualBlock(nn.Module):
    """UniMatch residual block: 2 × (conv3x3 → InstanceNorm → ReLU) with a 1x1 shortcut."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1, bias=False)
        self.norm1 = nn.InstanceNorm2d(cout)
        self.norm2 = nn.InstanceNorm2d(cout)
        self.shortcut = None
        if stride != 1 or cin != cout:
            # no bias before a norm: it would be cancelled (a parameter with a zero gradient)
            self.shortcut = nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride, bias=False), nn.InstanceNorm2d(cout))

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = F.relu(self.norm2(self.conv2(y)))
        if self.shortcut is not None:
            x = self.shortcut(x)
        return F.relu(x + y)


class CNNEncoder(nn.Module):
    """conv7x7/2 → layer1 (1/2) → layer2 (1/2) → layer3 (1/4) → conv1x1 to F (UniMatch's CNN)."""

    def __init__(self, channels: tuple[int, int, int], out_channels: int):
        super().__init__()
        c0, c1, c2 = channels
        self.conv1 = nn.Conv2d(3, c0, 7, stride=2, padding=3, bias=False)
        self.norm1 = nn.InstanceNorm2d(c0)
        self.layer1 = nn.Sequential(ResidualBlock(c0, c0), ResidualBlock(c0, c0))
        self.layer2 = nn.Sequential(ResidualBlock(c0, c1), ResidualBlock(c1, c1))
        self.layer3 = nn.Sequential(ResidualBlock(c1, c2, stride=2), ResidualBlock(c2, c2))
        self.conv2 = nn.Conv2d(c2, out_channels, 1)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``(N, 3, H, W)`` -> (1/2-res features ``(N, c1, H/2, W/2)``, 1/4-res ``(N, F, H/4, W/4)``)."""
        x = F.relu(self.norm1(self.conv1(x)))
        x = self.layer1(x)
        half = self.layer2(x)
        quarter = self.conv2(self.layer3(half))
        return half, quarter

