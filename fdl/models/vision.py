"""Camera images -> spatial vision tokens: a small CNN shared by all cameras plus a
learned camera embedding.

    VisionEncoder(n_cameras, channels=[16, 32, 64], d_model=96, n_tokens=16)
    forward(images (B, C, 3, S, S) uint8) -> (B, C * n_tokens, d_model)

Each stage halves the resolution (stride-2 conv, then a 3x3 conv); the final map is average-pooled
onto a sqrt(n_tokens)^2 grid (adaptive bins) and projected to d_model per cell.

Trained from scratch (no pretrained weights exist here). GroupNorm, not BatchNorm, so a sample's
tokens never depend on the rest of its batch or on train/eval mode (a cached prefix must equal a
recomputed one bit for bit).
"""

from __future__ import annotations

import math

import torch
from torch import nn


def _norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(math.gcd(8, channels), channels)


def adaptive_pool_matrix(
    height: int, width: int, grid: int, dtype=torch.float32, device=None
) -> torch.Tensor:
    """(height * width, grid * grid) averaging weights with AdaptiveAvgPool2d's bins ([floor(i
    h/g), ceil((i+1) h/g))).

    Pooling as a matmul is deterministic on every device (adaptive_avg_pool2d's CUDA backward is
    not, and the trainer runs with deterministic algorithms).
    """

    def bins(n: int) -> torch.Tensor:
        m = torch.zeros(n, grid, dtype=torch.float64)
        for i in range(grid):
            lo, hi = (i * n) // grid, -((-(i + 1) * n) // grid)
            m[lo:hi, i] = 1.0 / (hi - lo)
        return m

    return (
        torch.einsum("ai,bj->abij", bins(height), bins(width))
        .reshape(height * width, grid * grid)
        .to(device, dtype)
    )


class VisionEncoder(nn.Module):
    def __init__(self, n_cameras: int, channels: list[int], d_model: int, n_tokens: int):
        super().__init__()
        grid = math.isqrt(n_tokens)
        if grid * grid != n_tokens or n_tokens < 1:
            raise ValueError(
                f"model.vision_tokens must be a square number (tokens on a grid), got {n_tokens}"
            )
        if n_cameras < 1 or not channels:
            raise ValueError(
                f"need at least one camera and one CNN stage, got {n_cameras} cameras, channels "
                f"{channels}"
            )
        self.n_cameras, self.n_tokens, self.grid = n_cameras, n_tokens, grid
        layers: list[nn.Module] = []
        c_in = 3
        for c in channels:  # each stage halves the resolution: stride-2 conv, then a 3x3 conv
            layers += [
                nn.Conv2d(c_in, c, 3, stride=2, padding=1),
                _norm(c),
                nn.GELU(),
                nn.Conv2d(c, c, 3, padding=1),
                _norm(c),
                nn.GELU(),
            ]
            c_in = c
        self.cnn = nn.Sequential(*layers)
        self._pool_cache: dict[tuple, torch.Tensor] = {}
        self.proj = nn.Linear(c_in, d_model)
        self.spatial_embedding = nn.Parameter(torch.randn(n_tokens, d_model) * 0.02)
        self.camera_embedding = nn.Parameter(torch.randn(n_cameras, d_model) * 0.02)

    def _pool(self, features: torch.Tensor) -> torch.Tensor:
        key = (features.shape[-2], features.shape[-1], features.dtype, features.device)
        if key not in self._pool_cache:
            self._pool_cache[key] = adaptive_pool_matrix(key[0], key[1], self.grid, key[2], key[3])
        return self._pool_cache[key]

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, C, 3, S, S) uint8 -> (B, C * n_tokens, d_model), camera-major (camera
        0's tokens first)."""
        if images.ndim != 5 or images.shape[1] != self.n_cameras or images.shape[2] != 3:
            raise ValueError(
                f"images must be (B, {self.n_cameras}, 3, S, S), got {tuple(images.shape)}"
            )
        if images.dtype != torch.uint8:
            raise ValueError(f"images must be uint8 (0..255), got {images.dtype}")
        b, c = images.shape[:2]
        x = images.flatten(0, 1).float().div(127.5).sub(1.0)  # (B*C, 3, S, S) in [-1, 1]
        x = self.cnn(x)  # (B*C, c, h, w)
        x = self.proj((x.flatten(2) @ self._pool(x)).transpose(1, 2))  # (B*C, g*g, d)
        x = x.unflatten(0, (b, c)) + self.spatial_embedding + self.camera_embedding[:, None, :]
        return x.flatten(1, 2)
