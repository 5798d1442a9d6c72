"""The force-agnostic mode's pose adapter (paper Eq. 3): v_pose <- v_pose + W_out sigma(W_in h).

    adapter = PoseAdapter(d_model, rank, pose_index, action_dim)
    v = adapter(v (B, H, Da), h (B, H, d)) -> (B, H, Da)   # only the pose channels change

W_in: d -> rho, sigma = GELU, W_out: rho -> |pose| zero-initialised (no biases: phi is exactly
{z_nullF, W_in, W_out}), so at initialisation the adapter is the identity and stage 2 starts from
the teacher. Gripper channels are never touched.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class PoseAdapter(nn.Module):
    def __init__(self, d_model: int, rank: int, pose_index: list[int], action_dim: int):
        super().__init__()
        if rank < 1:
            raise ValueError(f"adapter.rank must be >= 1, got {rank}")
        if not pose_index or min(pose_index) < 0 or max(pose_index) >= action_dim:
            raise ValueError(
                f"pose channels {pose_index} do not fit an action of {action_dim} channels"
            )
        self.action_dim = action_dim
        self.w_in = nn.Linear(d_model, rank, bias=False)
        self.w_out = nn.Linear(rank, len(pose_index), bias=False)
        nn.init.zeros_(self.w_out.weight)
        self.register_buffer(
            "pose_index", torch.tensor(pose_index, dtype=torch.long), persistent=False
        )

    def delta(self, h: torch.Tensor) -> torch.Tensor:
        """(B, H, d) -> (B, H, |pose|): the pose-channel increment."""
        return self.w_out(F.gelu(self.w_in(h)))

    def forward(self, v: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """v (B, H, Da) plus the pose-channel increment of the hidden states h (B, H,
        d) -> (B, H, Da)."""
        return v.index_add(-1, self.pose_index, self.delta(h))
