"""Deepened ResNet-18 FPN: LoFTR's ResNetFPN_8_2 with two more stride-2 stages (1/16, 1/32).

Stem: conv 7x7 stride 2 (1 -> initial_dim), BN, ReLU. Five stages of two BasicBlocks at strides
2, 4, 8, 16, 32 with ``block_dims`` channels. FPN top-down from 1/32 back to 1/2: a conv1x1 lateral
per level, added to the bilinearly upsampled (align_corners=True) coarser output, then
conv3x3-BN-LeakyReLU-conv3x3 down to that level's channels.

Outputs for an input ``(B, 1, H, W)`` with H, W multiples of 32:
``f32 (B, block_dims[4], H/32, W/32)``, ``f8 (B, block_dims[2], H/8, W/8)``,
``f2 (B, block_dims[0], H/2, W/2)``.

Geometry: every downsampling is a stride-2 convolution with "same" padding, so feature (u, v) of
the stride-s map is centred on input pixel (s*u, s*v) in pixel-centre coordinates.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def conv1x1(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, kernel_size=1, stride=stride, padding=0, bias=False)


def conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, kernel_size=3, stride=stride, padding=1, bias=False)


def conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d, x: torch.Tensor) -> torch.Tensor:
    """``bn(conv(x))``; in eval mode as one convolution with the BatchNorm folded in (fewer passes)."""
    if bn.training or not isinstance(bn, nn.BatchNorm2d) or bn.running_var is None:
        return bn(conv(x))
    s = bn.weight * torch.rsqrt(bn.running_var + bn.eps)  # (C,)
    w = conv.weight * s[:, None, None, None]
    b = bn.bias - bn.running_mean * s
    if conv.bias is not None:
        b = b + conv.bias * s
    return F.conv2d(x, w, b, conv.stride, conv.padding, conv.dilation, conv.groups)


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = conv3x3(cin, cout, stride)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = conv3x3(cout, cout)
        self.bn2 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(conv1x1(cin, cout, stride), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(conv_bn(self.conv1, self.bn1, x))
        y = conv_bn(self.conv2, self.bn2, y)
        if self.downsample is not None:
            x = conv_bn(self.downsample[0], self.downsample[1], x)
        return self.relu(x + y)


def _stage(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(BasicBlock(cin, cout, stride), BasicBlock(cout, cout, 1))


def _head(c: int, cout: int) -> nn.Sequential:
    return nn.Sequential(conv3x3(c, c), nn.BatchNorm2d(c), nn.LeakyReLU(), conv3x3(c, cout))


def _run_head(head: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    return head[3](head[2](conv_bn(head[0], head[1], x)))


def _up2(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=True)


class ResNetFPN_32_8_2(nn.Module):
    """Backbone returning the 1/32, 1/8 and 1/2 feature maps (see the module docstring)."""

    def __init__(self, initial_dim: int, block_dims: tuple[int, int, int, int, int]):
        super().__init__()
        d1, d2, d3, d4, d5 = block_dims
        self.conv1 = nn.Conv2d(1, initial_dim, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(initial_dim)
        self.relu = nn.ReLU(inplace=True)
        self.layer1 = _stage(initial_dim, d1, 1)  # 1/2
        self.layer2 = _stage(d1, d2, 2)  # 1/4
        self.layer3 = _stage(d2, d3, 2)  # 1/8
        self.layer4 = _stage(d3, d4, 2)  # 1/16
        self.layer5 = _stage(d4, d5, 2)  # 1/32
        self.layer5_outconv = conv1x1(d5, d5)
        self.layer4_outconv = conv1x1(d4, d5)
        self.layer4_outconv2 = _head(d5, d4)
        self.layer3_outconv = conv1x1(d3, d4)
        self.layer3_outconv2 = _head(d4, d3)
        self.layer2_outconv = conv1x1(d2, d3)
        self.layer2_outconv2 = _head(d3, d2)
        self.layer1_outconv = conv1x1(d1, d2)
        self.layer1_outconv2 = _head(d2, d1)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.constant_(m.weight, 1)
                nn.init.constant_(m.bias, 0)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """x ``(B, 1, H, W)``, H and W multiples of 32 -> (f32, f8, f2)."""
        x0 = self.relu(conv_bn(self.conv1, self.bn1, x))
        if not self.training:
            # inference: NHWC activations (oneDNN's faster layout for these narrow convolutions;
            # same values up to float rounding). Training keeps NCHW (bit-identical to before).
            x0 = x0.contiguous(memory_format=torch.channels_last)
        x1 = self.layer1(x0)
        x2 = self.layer2(x1)
        x3 = self.layer3(x2)
        x4 = self.layer4(x3)
        x5 = self.layer5(x4)
        f32 = self.layer5_outconv(x5)
        f16 = _run_head(self.layer4_outconv2, self.layer4_outconv(x4) + _up2(f32))
        f8 = _run_head(self.layer3_outconv2, self.layer3_outconv(x3) + _up2(f16))
        f4 = _run_head(self.layer2_outconv2, self.layer2_outconv(x2) + _up2(f8))
        f2 = _run_head(self.layer1_outconv2, self.layer1_outconv(x1) + _up2(f4))
        return f32, f8, f2
