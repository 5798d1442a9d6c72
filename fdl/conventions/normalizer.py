"""z-score normalization of states, relative actions and wrenches, fitted on training episodes.

The normalizer is an nn.Module whose statistics are buffers, so every checkpoint of a model that
owns one carries it (and loads with weights_only=True). P(.) of docs/architecture.md sec. 3 is
`normalize_actions` restricted to the pose channels; a difference of normalized poses is a raw
difference divided by the std, which is why corrections live in normalized pose coordinates.

Wrench histories reach the networks as `normalize_wrench_history(values, mask)`: every valid sample
normalized like any reading, padded steps 0. A MEASURED zero wrench (a sensor reading 0 N and 0 N*m)
is therefore normalize_wrenches(0) = -mean/std, not the normalized 0 (which is the training-mean
wrench); `measured_zero_history` builds it, mask True (it is not the force-agnostic "unavailable").
"""

from __future__ import annotations

import torch
from torch import nn

# channels that never vary (e.g. a gripper kept closed) are scaled as if std were this
MIN_STD = 1e-3


class Normalizer(nn.Module):
    def __init__(self, state_dim: int, action_dim: int, wrench_dim: int):
        super().__init__()
        for name, dim in (("state", state_dim), ("action", action_dim), ("wrench", wrench_dim)):
            self.register_buffer(f"{name}_mean", torch.zeros(dim))
            self.register_buffer(f"{name}_std", torch.ones(dim))
        self.register_buffer("fitted", torch.tensor(False))

    @torch.no_grad()
    def fit(
        self, states: torch.Tensor, actions: torch.Tensor, wrenches: torch.Tensor
    ) -> Normalizer:
        """Fit on (N, Ds) states, (N, Da) relative action steps and (N, Dw) wrench samples."""
        for name, values in (("state", states), ("action", actions), ("wrench", wrenches)):
            if values.ndim != 2 or values.shape[1] != getattr(self, f"{name}_mean").numel():
                raise ValueError(f"cannot fit the {name} statistics on shape {tuple(values.shape)}")
            if not torch.isfinite(values).all():
                raise ValueError(
                    f"the {name} samples contain NaN or inf: fix or drop the offending episodes"
                )
            getattr(self, f"{name}_mean").copy_(values.double().mean(0).float())
            getattr(self, f"{name}_std").copy_(values.double().std(0).float().clamp_min(MIN_STD))
        self.fitted.fill_(True)
        return self

    def _check(self):
        if not bool(self.fitted):
            raise RuntimeError(
                "the normalizer has not been fitted (fit it on the training episodes first)"
            )

    def normalize_states(self, x: torch.Tensor) -> torch.Tensor:
        self._check()
        return (x - self.state_mean) / self.state_std

    def unnormalize_states(self, x: torch.Tensor) -> torch.Tensor:
        self._check()
        return x * self.state_std + self.state_mean

    def normalize_actions(self, x: torch.Tensor) -> torch.Tensor:
        self._check()
        return (x - self.action_mean) / self.action_std

    def unnormalize_actions(self, x: torch.Tensor) -> torch.Tensor:
        self._check()
        return x * self.action_std + self.action_mean

    def normalize_wrenches(self, x: torch.Tensor) -> torch.Tensor:
        self._check()
        return (x - self.wrench_mean) / self.wrench_std

    def unnormalize_wrenches(self, x: torch.Tensor) -> torch.Tensor:
        self._check()
        return x * self.wrench_std + self.wrench_mean

    def normalize_wrench_history(self, values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Network input of a physical history: values (..., T, Dw) in N and N*m, mask (...,
        T) -> 0 where padded."""
        return self.normalize_wrenches(values) * mask[..., None]


def measured_zero_history(
    normalizer: Normalizer, batch: int, length: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """A measured zero wrench (0 N, 0 N*m) at every step, as the networks receive it: (B, T, Dw),
    mask (B, T) True."""
    dim = normalizer.wrench_mean.numel()
    values = torch.zeros(batch, length, dim, device=normalizer.wrench_mean.device)
    mask = torch.ones(batch, length, dtype=torch.bool, device=values.device)
    return normalizer.normalize_wrench_history(values, mask), mask
