"""The action expert: [state token, force token?, H noisy action tokens] attending to
the prefix -> velocity.

    expert = ActionExpert(state_dim, action_dim, horizon, d_model, n_heads, n_layers)
    out = expert(prefix, state (B, Ds), force_token (B, d) or None, x_tau (B, H, Da),
        tau (B,) or (B, H))
    out.velocity (B, H, Da), out.hidden (B, H, d)   # final hidden states of the action tokens

Action token j = W_a x_tau,j + MLP(sinusoid(tau_j)) + step embedding j (tau_j = tau, or its own per
step). Each layer: self-attention among the suffix tokens (bidirectional), cross-attention to the
prefix tokens (prefix mask respected), feed-forward; pre-norm; final LayerNorm;
linear velocity head.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn

from fdl.models.prefix import Attention, FeedForward, Prefix


def sinusoidal_embedding(
    tau: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0
) -> torch.Tensor:
    """(B,) flow times in [0, 1] -> (B, dim) [sin, cos] features with geometric
    periods (as in pi0)."""
    if dim % 2:
        raise ValueError(f"the sinusoidal embedding needs an even width, got {dim}")
    fraction = torch.linspace(0.0, 1.0, dim // 2, device=tau.device, dtype=torch.float64)
    period = min_period * (max_period / min_period) ** fraction
    angle = tau.double()[:, None] * (2.0 * math.pi / period)[None, :]
    return torch.cat([angle.sin(), angle.cos()], dim=-1).to(tau.dtype)


def flow_time_embedding(time_mlp: nn.Module, tau: torch.Tensor, d_model: int) -> torch.Tensor:
    """(B,) flow times -> (B, d) time_mlp(sinusoid(tau))."""
    return time_mlp(sinusoidal_embedding(tau, d_model))


class ExpertOutput(NamedTuple):
    velocity: torch.Tensor  # (B, H, Da)
    hidden: torch.Tensor  # (B, H, d), final (normalized) hidden states of the action tokens


class ExpertBlock(nn.Module):
    def __init__(self, d_model: int, n_heads: int, dropout: float = 0.0):
        super().__init__()
        self.norm_self, self.self_attn = nn.LayerNorm(d_model), Attention(d_model, n_heads, dropout)
        self.norm_cross, self.cross_attn = (
            nn.LayerNorm(d_model),
            Attention(d_model, n_heads, dropout),
        )
        self.norm_ff, self.ff = nn.LayerNorm(d_model), FeedForward(d_model, dropout)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, prefix: Prefix) -> torch.Tensor:
        h = self.norm_self(x)
        x = x + self.drop(self.self_attn(h, h))
        x = x + self.drop(self.cross_attn(self.norm_cross(x), prefix.tokens, prefix.mask))
        return x + self.drop(self.ff(self.norm_ff(x)))


class ActionExpert(nn.Module):
    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        horizon: int,
        d_model: int,
        n_heads: int,
        n_layers: int,
        dropout: float = 0.0,
    ):
        super().__init__()
        self.state_dim, self.action_dim, self.horizon, self.d_model = (
            state_dim,
            action_dim,
            horizon,
            d_model,
        )
        self.state_in = nn.Linear(state_dim, d_model)
        self.action_in = nn.Linear(action_dim, d_model)
        self.time_mlp = nn.Sequential(
            nn.Linear(d_model, d_model), nn.SiLU(), nn.Linear(d_model, d_model)
        )
        self.step_embedding = nn.Parameter(torch.randn(horizon, d_model) * 0.02)
        # 0 = state, 1 = force, 2 = action
        self.type_embedding = nn.Parameter(torch.randn(3, d_model) * 0.02)
        self.blocks = nn.ModuleList(ExpertBlock(d_model, n_heads, dropout) for _ in range(n_layers))
        self.norm = nn.LayerNorm(d_model)
        self.head = nn.Linear(d_model, action_dim)

    def forward(
        self,
        prefix: Prefix,
        state: torch.Tensor,
        force_token: torch.Tensor | None,
        x_tau: torch.Tensor,
        tau: torch.Tensor,
    ) -> ExpertOutput:
        """The flow velocity (B, H, Da) and the action tokens' final hidden states (B, H, d) for
        state (B, Ds), force_token (B, d) or None, x_tau (B, H, Da) and flow times tau (B,), or one
        per chunk step (B, H)."""
        b = state.shape[0]
        if state.shape != (b, self.state_dim):
            raise ValueError(f"state must be (B, {self.state_dim}), got {tuple(state.shape)}")
        if x_tau.shape != (b, self.horizon, self.action_dim):
            raise ValueError(
                f"x_tau must be (B, H, Da) = ({b}, {self.horizon}, {self.action_dim}), "
                f"got {tuple(x_tau.shape)}"
            )
        if tau.shape not in ((b,), (b, self.horizon)):
            raise ValueError(
                f"tau must be (B,) = ({b},) or (B, H) = ({b}, {self.horizon}), got "
                f"{tuple(tau.shape)}"
            )
        if prefix.batch_size != b:
            raise ValueError(f"the prefix has batch size {prefix.batch_size}, the state {b}")
        suffix = [(self.state_in(state) + self.type_embedding[0])[:, None]]
        if force_token is not None:
            if force_token.shape != (b, self.d_model):
                raise ValueError(
                    f"force_token must be (B, d) = ({b}, {self.d_model}), got "
                    f"{tuple(force_token.shape)}"
                )
            suffix.append((force_token + self.type_embedding[1])[:, None])
        time = flow_time_embedding(self.time_mlp, tau.reshape(-1), self.d_model).reshape(
            b, -1, self.d_model
        )
        actions = self.action_in(x_tau) + time + self.step_embedding + self.type_embedding[2]
        x = torch.cat(suffix + [actions], dim=1)
        for block in self.blocks:
            x = block(x, prefix)
        hidden = self.norm(x[:, -self.horizon :])
        return ExpertOutput(self.head(hidden), hidden)
