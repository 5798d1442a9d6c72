"""The visual-language prefix E: vision tokens of all cameras + instruction tokens -> a
transformer -> tokens + mask.

    encoder = PrefixEncoder(n_cameras, vocab_size, d_model, n_heads, n_layers, ...)
    prefix = encoder(images (B, C, 3, S, S) uint8, tokens (B, L) int64, token_mask (B, L) bool)
    prefix.tokens (B, N, d), prefix.mask (B, N) bool (True = valid), N = C * vision_tokens + L

A Prefix is computed once per reference query and reused (target extraction, deployment). The
attention building blocks used by the action expert (and the stage-3 student) live here too.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from fdl.models.language import InstructionEmbedding
from fdl.models.vision import VisionEncoder


class Prefix(NamedTuple):
    tokens: torch.Tensor  # (B, N, d)
    mask: torch.Tensor  # (B, N) bool, True = valid token

    @property
    def batch_size(self) -> int:
        return self.tokens.shape[0]

    def take(self, index: torch.Tensor) -> Prefix:
        """Rows by index (repetition allowed): e.g. one cached prefix for several queries."""
        return Prefix(self.tokens[index], self.mask[index])

    @staticmethod
    def cat(prefixes: list[Prefix]) -> Prefix:
        return Prefix(
            torch.cat([p.tokens for p in prefixes]), torch.cat([p.mask for p in prefixes])
        )

    def detach(self) -> Prefix:
        return Prefix(self.tokens.detach(), self.mask)

    def to(self, device) -> Prefix:
        return Prefix(self.tokens.to(device), self.mask.to(device))


class Attention(nn.Module):
    """Multi-head attention (scaled_dot_product_attention); `key_mask` (B, Nk) bool, True = may be
    attended; `allowed` (Nq, Nk) bool, the same for every row: which key each query may attend
    (e.g. a causal mask)."""

    def __init__(self, d_model: int, n_heads: int, dropout: float = 0.0):
        super().__init__()
        if d_model % n_heads:
            raise ValueError(f"model.d_model={d_model} is not divisible by model.n_heads={n_heads}")
        self.n_heads, self.dropout = n_heads, dropout
        self.q = nn.Linear(d_model, d_model)
        self.kv = nn.Linear(d_model, 2 * d_model)
        self.out = nn.Linear(d_model, d_model)

    def forward(
        self,
        x: torch.Tensor,
        context: torch.Tensor,
        key_mask: torch.Tensor | None = None,
        allowed: torch.Tensor | None = None,
    ) -> torch.Tensor:
        b, n, d = x.shape
        q = self.q(x).view(b, n, self.n_heads, -1).transpose(1, 2)
        k, v = (
            self.kv(context).view(b, context.shape[1], 2, self.n_heads, -1).permute(2, 0, 3, 1, 4)
        )
        mask = None if key_mask is None else key_mask[:, None, None, :]
        if allowed is not None:
            mask = allowed if mask is None else mask & allowed
        y = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        )
        return self.out(y.transpose(1, 2).reshape(b, n, d))


class FeedForward(nn.Sequential):
    def __init__(self, d_model: int, dropout: float = 0.0, mult: int = 4):
        super().__init__(
            nn.Linear(d_model, mult * d_model),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(mult * d_model, d_model),
        )


class SelfAttentionBlock(nn.Module):
    """Pre-norm transformer block: x + SA(LN x) (keys restricted by `mask`), then x + FF(LN x)."""

    def __init__(self, d_model: int, n_heads: int, dropout: float = 0.0):
        super().__init__()
        self.norm1, self.attn = nn.LayerNorm(d_model), Attention(d_model, n_heads, dropout)
        self.norm2, self.ff = nn.LayerNorm(d_model), FeedForward(d_model, dropout)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        h = self.norm1(x)
        x = x + self.drop(self.attn(h, h, mask))
        return x + self.drop(self.ff(self.norm2(x)))


class PrefixEncoder(nn.Module):
    def __init__(
        self,
        n_cameras: int,
        vocab_size: int,
        d_model: int,
        n_heads: int,
        n_layers: int,
        vision_channels: list[int],
        vision_tokens: int,
        max_instruction_tokens: int,
        dropout: float = 0.0,
    ):
        super().__init__()
        self.vision = VisionEncoder(n_cameras, list(vision_channels), d_model, vision_tokens)
        self.language = InstructionEmbedding(vocab_size, d_model, max_instruction_tokens)
        # 0 = vision, 1 = language
        self.type_embedding = nn.Parameter(torch.randn(2, d_model) * 0.02)
        self.blocks = nn.ModuleList(
            SelfAttentionBlock(d_model, n_heads, dropout) for _ in range(n_layers)
        )
        self.norm = nn.LayerNorm(d_model)

    def forward(
        self, images: torch.Tensor, tokens: torch.Tensor, token_mask: torch.Tensor
    ) -> Prefix:
        if token_mask.shape != tokens.shape or token_mask.dtype != torch.bool:
            raise ValueError(
                f"token_mask must be bool of the tokens' shape {tuple(tokens.shape)}, "
                f"got {token_mask.dtype} {tuple(token_mask.shape)}"
            )
        if images.shape[0] != tokens.shape[0]:
            raise ValueError(
                f"images and tokens disagree on the batch size: {images.shape[0]} vs "
                f"{tokens.shape[0]}"
            )
        vis = self.vision(images) + self.type_embedding[0]
        lang = self.language(tokens) + self.type_embedding[1]
        x = torch.cat([vis, lang], dim=1)
        mask = torch.cat([token_mask.new_ones(vis.shape[:2]), token_mask], dim=1)
        for block in self.blocks:
            x = block(x, mask)
        x = self.norm(x).masked_fill(~mask[..., None], 0.0)  # padded tokens carry nothing
        return Prefix(x, mask)
