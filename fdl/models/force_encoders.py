"""Wrench history encoders: F_t (B, T, 6A) with validity mask (B, T) -> one force token (B, d).

    CausalTCN(wrench_dim, d_model, channels, kernel_size, dilations)
        # the teacher's E_T^F (Eq. 1), reusable
    CausalTCN(...).stream(force, mask) -> (B, T, d)        # a token per step (implicit_rdp's force)
    InstantForceEncoder(wrench_dim, d_model)                    # ForceVLA: latest valid sample only
    build_force_encoder(model_cfg, wrench_dim) -> module or None
        # model.force_encoder: tcn | instant | none

The history is oldest first and its last row is time t. Padded steps (mask False, before the
episode start) are zeroed and the mask is fed as an extra channel, so "unavailable" differs from a
measured zero wrench. NaN/inf in a valid step is an error.
"""

from __future__ import annotations

from math import isfinite

import torch
import torch.nn.functional as F
from torch import nn

from fdl.config.schema import FORCE_ENCODERS


def _check_history(force: torch.Tensor, mask: torch.Tensor, wrench_dim: int) -> None:
    if force.ndim != 3 or force.shape[-1] != wrench_dim:
        raise ValueError(f"force must be (B, T, {wrench_dim}), got {tuple(force.shape)}")
    if mask.shape != force.shape[:2] or mask.dtype != torch.bool:
        raise ValueError(
            f"force_mask must be bool (B, T) = {tuple(force.shape[:2])}, got {mask.dtype} "
            f"{tuple(mask.shape)}"
        )
    if (
        not torch.compiler.is_exporting() and not torch.isfinite(force[mask]).all()
    ):  # an exported graph: its runtime checks
        raise ValueError("the wrench history contains NaN or inf at valid steps")


def check_history(force: torch.Tensor, mask: torch.Tensor, wrench_dim: int) -> None:
    """The same checks, fast where every value is finite (a finite sum: all finite), as on almost
    every query: what the per-query inference paths call (fdl.models.student_inference,
    fdl.deploy.onnx_student)."""
    if (
        force.ndim != 3
        or force.shape[-1] != wrench_dim
        or mask.shape != force.shape[:2]
        or mask.dtype != torch.bool
        or not isfinite(force.sum())
    ):
        # raises, unless non-finite values sit only at padded steps
        _check_history(force, mask, wrench_dim)


def _masked_input(force: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, T, D), (B, T) -> (B, T, D + 1): padded steps zeroed (NaN-safe), validity as
    the last channel."""
    m = mask[..., None]
    return torch.cat([torch.where(m, force, torch.zeros_like(force)), m.to(force.dtype)], dim=-1)


class CausalConv1d(nn.Conv1d):
    """Conv1d over (B, C, T) whose output at step s sees only steps <= s (left padding)."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, dilation: int = 1):
        super().__init__(c_in, c_out, kernel_size, dilation=dilation)
        self.left = (kernel_size - 1) * dilation

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(F.pad(x, (self.left, 0)))


class CausalTCN(nn.Module):
    """Dilated causal residual TCN; the feature of the last step (time
    t) -> Linear -> LayerNorm -> (B, d)."""

    def __init__(
        self,
        wrench_dim: int,
        d_model: int,
        channels: int = 32,
        kernel_size: int = 3,
        dilations: list[int] | tuple[int, ...] = (1, 2, 4),
        dropout: float = 0.0,
    ):
        super().__init__()
        self.wrench_dim = wrench_dim
        self.inp = nn.Conv1d(wrench_dim + 1, channels, 1)
        self.convs = nn.ModuleList(
            CausalConv1d(channels, channels, kernel_size, d) for d in dilations
        )
        self.mixes = nn.ModuleList(nn.Conv1d(channels, channels, 1) for _ in dilations)
        self.drop = nn.Dropout(dropout)
        self.out = nn.Sequential(nn.Linear(channels, d_model), nn.LayerNorm(d_model))
        # history steps that reach the output
        self.receptive_field = 1 + (kernel_size - 1) * sum(dilations)

    def _features(self, force: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(B, c, T): the causal feature of every step."""
        _check_history(force, mask, self.wrench_dim)
        x = self.inp(_masked_input(force, mask).transpose(1, 2))  # (B, c, T)
        for conv, mix in zip(self.convs, self.mixes, strict=True):
            x = x + self.drop(mix(F.gelu(conv(F.gelu(x)))))
        return x

    def forward(self, force: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """force (B, T, wrench_dim), mask (B, T) bool -> (B, d)."""
        return self.out(self._features(force, mask)[:, :, -1])

    def stream(self, force: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """force (B, T, wrench_dim), mask (B, T) -> (B, T, d): every step's token, step s from
        the samples <= s."""
        return self.out(self._features(force, mask).transpose(1, 2))


class InstantForceEncoder(nn.Module):
    """ForceVLA-style: MLP of the latest valid wrench sample and its validity flag -> (B, d)."""

    def __init__(self, wrench_dim: int, d_model: int, hidden: int | None = None):
        super().__init__()
        self.wrench_dim = wrench_dim
        hidden = hidden or d_model
        self.mlp = nn.Sequential(
            nn.Linear(wrench_dim + 1, hidden),
            nn.GELU(),
            nn.Linear(hidden, d_model),
            nn.LayerNorm(d_model),
        )

    def forward(self, force: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        _check_history(force, mask, self.wrench_dim)
        steps = torch.arange(mask.shape[1], device=mask.device)
        # latest valid step (0 if none)
        last = torch.where(mask, steps, -1).amax(dim=1).clamp_min(0)
        x = _masked_input(force, mask)[
            torch.arange(force.shape[0], device=force.device), last
        ]  # (B, D + 1)
        return self.mlp(x)


def build_force_encoder(model_cfg, wrench_dim: int) -> nn.Module | None:
    """The force encoder named by model.force_encoder; None for `none` (no force token at all)."""
    kind = model_cfg.force_encoder
    if kind == "tcn":
        t = model_cfg.tcn
        return CausalTCN(
            wrench_dim,
            model_cfg.d_model,
            t.channels,
            t.kernel_size,
            list(t.dilations),
            model_cfg.dropout,
        )
    if kind == "instant":
        return InstantForceEncoder(wrench_dim, model_cfg.d_model)
    if kind == "none":
        return None
    raise ValueError(f"model.force_encoder={kind!r} is not one of {FORCE_ENCODERS}")
