"""The correction student (docs/architecture.md sec. 4 "Student", paper Eq. 11-13):
reference + force history -> corrections.

    student = CorrectionStudent(StudentConfig(d_model=64, ...), n_arms=A, d_prefix=d_E)
    dF_hat, dD_hat = student(context, force, force_mask, state, reference, timing)
        context    Prefix: pooled prefix E_bar_k tokens (B, N, d_E), mask (B, N) bool (>= 1
                   valid token per row)
        force      (B, T, 6A) recent wrench history (normalized, oldest first),
                   force_mask (B, T) bool
        state      (B, 10A) normalized current state S_t
        reference  (B, K, 9A) A_k^ref(t_1..t_K): the stored reference interpolated at the K
                   correction step times (fdl.conventions.timing.interpolate_chunk),
                   normalized pose channels
        timing     (B, 2) xi_{t,k} = [cache age t - t_k (s), interpolation
                   phase] (fdl.data.schedule)
        -> dF_hat, dD_hat (B, K, 9A) force and delay corrections in normalized pose coordinates
    With heads = single, dF_hat is the one head's total and dD_hat zeros; with force_input = false
    that head runs on Mask_F(C_t) (the wrench never enters: the a2c2 method).

More: docs/training.md, "The correction student's network".
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict

import torch
from torch import nn

from fdl.config.schema import StudentConfig
from fdl.conventions.layout import PER_ARM, POSE_PER_ARM, WRENCH_PER_ARM
from fdl.models.force_encoders import CausalTCN
from fdl.models.prefix import Attention, FeedForward, Prefix, SelfAttentionBlock
from fdl.models.student_inference import FusedStudent

TOKEN_TYPES = ("context", "force", "state", "reference", "timing", "query")
N_TIMING = 2


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters (optionally only those with requires_grad)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def check_inputs(
    context: Prefix,
    force: torch.Tensor,
    state: torch.Tensor,
    reference: torch.Tensor,
    timing: torch.Tensor,
    state_dim: int,
    k_steps: int,
    pose_dim: int,
    d_prefix: int,
) -> int:
    """The batch size B of inputs in the student's contract (module doc); a ValueError naming
    the first wrong one.

    The wrench history is checked by its encoder (fdl.models.force_encoders). While a graph is
    exported (torch.export, fdl.deploy.onnx_student) only shapes are checked: the values are
    checked by its runtime."""
    b = state.shape[0]
    tokens, mask = context
    n = tokens.shape[1]
    for name, x, shape in (
        ("state", state, (b, state_dim)),
        ("reference", reference, (b, k_steps, pose_dim)),
        ("timing", timing, (b, N_TIMING)),
        ("context.tokens", tokens, (b, n, d_prefix)),
        ("context.mask", mask, (b, n)),
    ):
        if x.shape != shape:
            raise ValueError(f"student input {name} must be {shape}, got {tuple(x.shape)}")
    if force.shape[0] != b:
        raise ValueError(f"the wrench history has batch size {force.shape[0]}, the state {b}")
    if mask.dtype != torch.bool or not (
        torch.compiler.is_exporting() or bool(mask.any() if b == 1 else mask.any(dim=1).all())
    ):
        raise ValueError("context.mask must be bool with at least one valid prefix token per row")
    return b


class CorrectionStudent(nn.Module):
    def __init__(self, config: StudentConfig | Mapping | None, n_arms: int, d_prefix: int):
        super().__init__()
        cfg = self.config = (
            config
            if isinstance(config, StudentConfig)
            else StudentConfig.from_mapping(config or {})
        )
        self.n_arms, self.d_prefix = int(n_arms), int(d_prefix)
        self.state_dim, self.pose_dim, self.wrench_dim = (
            PER_ARM * n_arms,
            POSE_PER_ARM * n_arms,
            WRENCH_PER_ARM * n_arms,
        )
        self.k_steps, self.d_model = cfg.K, cfg.d_model
        d, c = cfg.d_model, cfg.context_tokens
        self.force_slot = c  # token index of u_F
        self.n_tokens = c + 5  # Z_ctx, u_F, state, reference, timing, q_corr

        self.context_in = nn.Sequential(nn.Linear(d_prefix, d), nn.LayerNorm(d))
        self.context_queries = nn.Parameter(torch.randn(c, d) * 0.02)
        self.context_attn = Attention(d, cfg.n_heads, cfg.dropout)
        self.context_norm, self.context_ff = nn.LayerNorm(d), FeedForward(d, cfg.dropout)
        self.force_encoder = CausalTCN(
            self.wrench_dim,
            d,
            cfg.tcn_channels,
            cfg.tcn_kernel_size,
            list(cfg.tcn_dilations),
            cfg.dropout,
        )
        self.state_in = nn.Linear(self.state_dim, d)
        self.reference_in = nn.Linear(cfg.K * self.pose_dim, d)
        self.timing_in = nn.Sequential(nn.Linear(N_TIMING, d), nn.GELU(), nn.Linear(d, d))
        self.type_embedding = nn.Parameter(torch.randn(len(TOKEN_TYPES), d) * 0.02)
        self.q_corr = nn.Parameter(torch.randn(d) * 0.02)
        self.blocks = nn.ModuleList(
            SelfAttentionBlock(d, cfg.n_heads, cfg.dropout) for _ in range(cfg.n_layers)
        )
        self.norm = nn.LayerNorm(d)
        # W_force (the sum's head when heads = single)
        self.force_head = nn.Linear(d, cfg.K * self.pose_dim)
        # W_delay
        self.delay_head = nn.Linear(d, cfg.K * self.pose_dim) if cfg.heads == "separate" else None

    def spec(self) -> dict:
        """Constructor arguments as plain containers: CorrectionStudent(**student.spec()) rebuilds
        the architecture."""
        config = asdict(self.config)
        config["tcn_dilations"] = list(config["tcn_dilations"])
        return {"config": config, "n_arms": self.n_arms, "d_prefix": self.d_prefix}

    # --- tokens -----------------------------------------------------------------------------------
    def _check(self, context: Prefix, force, force_mask, state, reference, timing) -> int:
        return check_inputs(
            context,
            force,
            state,
            reference,
            timing,
            self.state_dim,
            self.k_steps,
            self.pose_dim,
            self.d_prefix,
        )

    def context_tokens(self, context: Prefix) -> torch.Tensor:
        """Pooled prefix (B, N, d_E) + mask -> Z_ctx (B, context_tokens, d) by masked
        attention pooling."""
        kv = self.context_in(context.tokens)
        q = self.context_queries.expand(kv.shape[0], -1, -1)
        z = q + self.context_attn(q, kv, context.mask)
        return z + self.context_ff(self.context_norm(z))

    def tokens(
        self,
        context: Prefix,
        force: torch.Tensor,
        force_mask: torch.Tensor,
        state: torch.Tensor,
        reference: torch.Tensor,
        timing: torch.Tensor,
    ) -> torch.Tensor:
        """The conditioning set C_t and q_corr with type embeddings: (B, n_tokens, d),
        u_F at `force_slot`."""
        b = self._check(context, force, force_mask, state, reference, timing)
        te = self.type_embedding
        parts = [
            self.context_tokens(context) + te[0],
            (self.force_encoder(force, force_mask) + te[1])[:, None],
            (self.state_in(state) + te[2])[:, None],
            (self.reference_in(reference.flatten(1)) + te[3])[:, None],
            (self.timing_in(timing) + te[4])[:, None],
            (self.q_corr + te[5]).expand(b, 1, -1),
        ]
        return torch.cat(parts, dim=1)

    def mask_force(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mask_F(C_t): the force slot's content replaced by its type embedding alone, and
        the key mask (B, L)."""
        s = self.force_slot
        blank = self.type_embedding[1].expand(tokens.shape[0], 1, -1)
        masked = torch.cat([tokens[:, :s], blank, tokens[:, s + 1 :]], dim=1)
        key_mask = torch.ones(tokens.shape[:2], dtype=torch.bool, device=tokens.device)
        key_mask[:, s] = False
        return masked, key_mask

    def _single_pass(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The one pass of a single head: every token, or
        (student.force_input = false) Mask_F of them."""
        return (tokens, None) if self.config.force_input else self.mask_force(tokens)

    # --- Phi and the heads ------------------------------------------------------------------------
    def phi(self, tokens: torch.Tensor, key_mask: torch.Tensor | None = None) -> torch.Tensor:
        """One evaluation of the shared attention module: (B, L, d), key mask (B,
        L) | None -> q_corr output (B, d)."""
        x = tokens
        for block in self.blocks:
            x = block(x, key_mask)
        return self.norm(x[:, -1])

    def _head(self, head: nn.Linear, h: torch.Tensor) -> torch.Tensor:
        return head(h).view(h.shape[0], self.k_steps, self.pose_dim)

    def forward(
        self,
        context: Prefix,
        force: torch.Tensor,
        force_mask: torch.Tensor,
        state: torch.Tensor,
        reference: torch.Tensor,
        timing: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (dF_hat, dD_hat), each (B, K, 9A); both passes of Phi in one batched call
        (see the module doc)."""
        tokens = self.tokens(context, force, force_mask, state, reference, timing)
        if self.delay_head is None:
            total = self._head(self.force_head, self.phi(*self._single_pass(tokens)))
            return total, torch.zeros_like(total)
        b = tokens.shape[0]
        masked, delay_keys = self.mask_force(tokens)
        key_mask = torch.cat([torch.ones_like(delay_keys), delay_keys])
        h = self.phi(torch.cat([tokens, masked]), key_mask)
        return self._head(self.force_head, h[:b]), self._head(self.delay_head, h[b:])

    def forward_separate(
        self,
        context: Prefix,
        force: torch.Tensor,
        force_mask: torch.Tensor,
        state: torch.Tensor,
        reference: torch.Tensor,
        timing: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The same outputs as `forward` with the two passes of Phi run one after the other
        (reference/tests)."""
        if self.delay_head is None:
            return self.forward(context, force, force_mask, state, reference, timing)
        tokens = self.tokens(context, force, force_mask, state, reference, timing)
        masked, delay_keys = self.mask_force(tokens)
        return self._head(self.force_head, self.phi(tokens)), self._head(
            self.delay_head, self.phi(masked, delay_keys)
        )

    # --- inference ------------------------------------------------------------------------------
    def compile_inference(self) -> FusedStudent:
        """The fused inference path of the CURRENT weights (fdl.models.student_inference): a
        callable with forward's arguments and outputs, equal up to float rounding, without autograd;
        compile again after changing them."""
        return FusedStudent(self)


def random_inputs(
    student: CorrectionStudent,
    batch_size: int,
    n_context: int = 8,
    history: int = 11,
    generator: torch.Generator | None = None,
) -> dict:
    """Random inputs in the student's contract (tests and benchmarks): keyword
    arguments of forward()."""
    g, b = generator, batch_size
    lengths = torch.randint(1, n_context + 1, (b,), generator=g)
    context_mask = torch.arange(n_context)[None, :] < lengths[:, None]
    force_mask = (
        torch.arange(history)[None, :] >= torch.randint(0, history, (b,), generator=g)[:, None]
    )
    tokens = torch.randn(b, n_context, student.d_prefix, generator=g) * context_mask[..., None]
    return {
        "context": Prefix(tokens, context_mask),
        "force": torch.randn(b, history, student.wrench_dim, generator=g) * force_mask[..., None],
        "force_mask": force_mask,
        "state": torch.randn(b, student.state_dim, generator=g),
        "reference": torch.randn(b, student.k_steps, student.pose_dim, generator=g),
        "timing": torch.stack(
            [torch.rand(b, generator=g) * 0.6, torch.rand(b, generator=g)], dim=-1
        ),
    }
