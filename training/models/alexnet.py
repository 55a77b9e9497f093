"""The paper's AlexNet-style network (Redmon & Angelova 2015, after Krizhevsky et al. 2012).

Five convolutions with local response normalisation after the first two and
max-pooling after layers 1, 2 and 5; the three fully connected layers live in
the head (:mod:`training.models.heads`) so that one head module serves every
output kind. Random initialisation: no ImageNet weights are available for it.
"""

from __future__ import annotations

import torch
from torch import nn


def _ch(base: int, width: float) -> int:
    return max(8, round(base * width))


class AlexNetFeatures(nn.Module):
    """``(N, C, S, S)`` -> ``(N, 256 * width, s, s)``; ``s = 6`` at ``S = 224``.

    ``width`` scales every layer's channel count (1.0 = the paper's 96/256/384/384/256).
    """

    def __init__(self, in_channels: int = 3, width: float = 1.0, lrn: bool = True) -> None:
        super().__init__()
        c1, c2, c3, c4, c5 = (_ch(b, width) for b in (96, 256, 384, 384, 256))

        def norm() -> nn.Module:
            # Krizhevsky's constants: size 5, alpha 1e-4, beta 0.75, k 2.
            return nn.LocalResponseNorm(5, alpha=1e-4, beta=0.75, k=2.0) if lrn else nn.Identity()

        self.layers = nn.Sequential(
            nn.Conv2d(in_channels, c1, kernel_size=11, stride=4, padding=2),
            nn.ReLU(inplace=True),
            norm(),
            nn.MaxPool2d(kernel_size=3, stride=2),
            nn.Conv2d(c1, c2, kernel_size=5, padding=2),
            nn.ReLU(inplace=True),
            norm(),
            nn.MaxPool2d(kernel_size=3, stride=2),
            nn.Conv2d(c2, c3, kernel_size=3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(c3, c4, kernel_size=3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(c4, c5, kernel_size=3, padding=1),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(kernel_size=3, stride=2),
        )
        self.out_channels = c5
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


def alexnet_feature_size(input_size: int) -> int:
    """Spatial side of :class:`AlexNetFeatures`' output for a square input of side ``input_size``."""
    s = (input_size + 4 - 11) // 4 + 1
    s = (s - 3) // 2 + 1
    s = (s - 3) // 2 + 1
    s = (s - 3) // 2 + 1
    if s < 1:
        raise ValueError(f"input_size {input_size} is too small for alexnet (needs at least 63)")
    return s
