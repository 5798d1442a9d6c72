"""ImplicitRDP (Chen et al. 2025, arXiv 2512.10946) at our scale: slow visual tokens and a fast,
causal force-token sequence aligned with the action chunk, in one flow-matching network.

    policy = ImplicitRDP.from_config(cfg, vocab, n_arms, n_cameras)
    prefix = policy.encode_prefix(images (B, C, 3, S, S), tokens, token_mask (B, L))  # once a chunk
    chunk = policy.sample(prefix, state (B, Ds), (force (B, Ls, 6A), force_mask), eps (B, H, Da))
    flow, virtual = policy.losses(batch)   # training: flow matching + virtual-target regularization

Tokens. Slow: the visual-language prefix E (the teacher's PrefixEncoder) and a state token S_t.
Fast: a force token per chunk step j, the teacher's causal TCN along the chunk's wrench stream
(fdl.conventions.timing.ChunkForceStream: history before t, then the chunk's window; Ls samples)
read at the latest sample <= t_j = t + (j-1)/f_A. Action tokens: the H noisy steps with a flow-time
embedding, as in the teacher.

Causality. Masked attention: the state token sees itself, force token j the state and force tokens
<= j, action token j the state, force tokens <= j and action tokens <= j; every token cross-attends
to E. Velocity step j (so a chunk from a given eps) depends on the wrench up to t_j only, bit for
bit (tests/test_implicit_rdp.py). State and force tokens never attend to actions: their normalized
per-layer keys (`context`) are computed once per chunk for all Euler steps.

Virtual-target loss. A linear head on force token j's final state predicts an impedance model's
virtual target at t_j, x_vt = x - K^-1 w (the rest pose of the controller's spring holding the
measured wrench w on the end effector; K = model.implicit_rdp.stiffness_*), relative to S_t,
normalized (pose channels): the force mapped into action space (targets: chunk_data).

Deviations from the paper: flow matching with Euler steps, not DDIM diffusion (both deterministic
given the noise); the teacher's causal TCN, not a GRU, as force encoder (the masked force-token
attention carries the longer memory); virtual targets from our controller's fixed stiffness, not the
paper's force-adaptive one. Deployment re-generates chunks as wrench samples arrive (regeneration).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn

from fdl.config.schema import FlowConfig, ModelConfig
from fdl.conventions.layout import PER_ARM, POSE_PER_ARM, WRENCH_PER_ARM
from fdl.conventions.normalizer import Normalizer
from fdl.conventions.timing import ChunkForceStream
from fdl.models.action_expert import ExpertBlock, flow_time_embedding
from fdl.models.flow import euler_sample, flow_matching_loss, masked_mse
from fdl.models.force_encoders import CausalTCN
from fdl.models.language import InstructionTokenizer
from fdl.models.prefix import Prefix, PrefixEncoder

ARCHITECTURE = "implicit_rdp"  # model.architecture of this policy


def is_implicit_rdp(spec: dict) -> bool:
    """Whether a stored model spec (a checkpoint's teacher_spec) is this policy's."""
    return spec.get("model", {}).get("architecture") == ARCHITECTURE


class Context(NamedTuple):
    """What a chunk's state and force tokens give the action tokens: per layer the normalized keys
    (B, 1 + H, d), and the final, normalized force-token states (B, H, d) the
    virtual-target head reads."""

    keys: list[torch.Tensor]
    force: torch.Tensor


class MaskedBlock(ExpertBlock):
    """The action expert's block with masked self-attention onto given keys (then the prefix,
    then feed-forward)."""

    def forward(
        self,
        x: torch.Tensor,
        h: torch.Tensor,
        keys: torch.Tensor,
        allowed: torch.Tensor,
        prefix: Prefix,
    ) -> torch.Tensor:
        """x (B, N, d), h = norm_self(x), keys (B, M, d) normalized tokens x may attend
        where allowed (N, M)."""
        x = x + self.drop(self.self_attn(h, keys, allowed=allowed))
        x = x + self.drop(self.cross_attn(self.norm_cross(x), prefix.tokens, prefix.mask))
        return x + self.drop(self.ff(self.norm_ff(x)))


def causal_masks(horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(context (1 + H, 1 + H), actions (H, 1 + 2H)) bool: which keys each token may attend
    (see the module doc).

    Context tokens are [state, force_1..H], action token j attends [state,
    force_1..j | action_1..j]."""
    steps = torch.arange(horizon)
    context = torch.ones(1 + horizon, 1 + horizon, dtype=torch.bool).tril()
    to_context = torch.cat(
        [torch.ones(horizon, 1, dtype=torch.bool), steps[None, :] <= steps[:, None]], dim=1
    )
    return context, torch.cat([to_context, steps[None, :] <= steps[:, None]], dim=1)


class ImplicitRDP(nn.Module):
    def __init__(
        self, model, flow, vocab: list[str], n_arms: int, n_cameras: int, force_stream: dict
    ):
        super().__init__()
        m = self.model_cfg = OmegaConf.merge(OmegaConf.structured(ModelConfig), model)
        self.flow_cfg = OmegaConf.merge(OmegaConf.structured(FlowConfig), flow)
        if m.architecture != ARCHITECTURE:
            raise ValueError(
                f"ImplicitRDP needs model.architecture={ARCHITECTURE}, got {m.architecture}"
            )
        if m.force_encoder != "tcn":
            raise ValueError(
                f"model.architecture={ARCHITECTURE} encodes force with the causal TCN: set "
                f"model.force_encoder=tcn (got {m.force_encoder})"
            )
        self.stream = ChunkForceStream(**force_stream)
        self.tokenizer = InstructionTokenizer(vocab)
        self.n_arms, self.n_cameras, self.horizon = int(n_arms), int(n_cameras), int(m.horizon)
        if self.stream.horizon != self.horizon:
            raise ValueError(
                f"the force stream covers {self.stream.horizon} steps, the chunk has {self.horizon}"
            )
        self.state_dim = self.action_dim = PER_ARM * self.n_arms
        # its fast tokens read the TCP wrench stream (model.force_signal)
        self.force_signal = "wrench"
        self.torque_head = None  # no auxiliary torque head (TA-VLA's; the teachers' interface)
        self.force_dim, self.pose_dim = WRENCH_PER_ARM * self.n_arms, POSE_PER_ARM * self.n_arms
        self.normalizer = Normalizer(self.state_dim, self.action_dim, self.force_dim)
        d = self.d_model = int(m.d_model)
        self.prefix_encoder = PrefixEncoder(
            self.n_cameras,
            len(self.tokenizer),
            d,
            m.n_heads,
            m.prefix_layers,
            list(m.vision_channels),
            m.vision_tokens,
            m.max_instruction_tokens,
            m.dropout,
        )
        t = m.tcn
        self.force_encoder = CausalTCN(
            self.force_dim, d, t.channels, t.kernel_size, list(t.dilations), m.dropout
        )
        self.state_in = nn.Linear(self.state_dim, d)
        self.action_in = nn.Linear(self.action_dim, d)
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        # shared by force and action step j
        self.step_embedding = nn.Parameter(torch.randn(self.horizon, d) * 0.02)
        # 0 = state, 1 = force, 2 = action
        self.type_embedding = nn.Parameter(torch.randn(3, d) * 0.02)
        self.blocks = nn.ModuleList(
            MaskedBlock(d, m.n_heads, m.dropout) for _ in range(m.expert_layers)
        )
        self.norm, self.head = nn.LayerNorm(d), nn.Linear(d, self.action_dim)
        self.force_norm, self.virtual_target_head = nn.LayerNorm(d), nn.Linear(d, self.pose_dim)
        context_mask, action_mask = causal_masks(self.horizon)
        self.register_buffer("context_mask", context_mask, persistent=False)
        self.register_buffer("action_mask", action_mask, persistent=False)
        self.register_buffer("step_ends", torch.from_numpy(self.stream.step_ends), persistent=False)

    @classmethod
    def from_config(
        cls, cfg: DictConfig, vocab: list[str], n_arms: int, n_cameras: int
    ) -> ImplicitRDP:
        """From a full run config (its model and flow sections; the stream's rates from data)."""
        d = cfg.data
        stream = {
            "history_s": float(d.force_history_s),
            "horizon": int(cfg.model.horizon),
            "image_hz": float(d.image_hz),
            "rate_hz": float(d.control_hz),
        }
        return cls(cfg.model, cfg.flow, vocab, n_arms, n_cameras, stream)

    def spec(self) -> dict:
        """The constructor arguments as plain containers: ImplicitRDP(**policy.spec()) rebuilds
        the architecture."""
        s = self.stream
        return {
            "model": OmegaConf.to_container(self.model_cfg),
            "flow": OmegaConf.to_container(self.flow_cfg),
            "vocab": self.vocab,
            "n_arms": self.n_arms,
            "n_cameras": self.n_cameras,
            "force_stream": {
                "history_s": s.history_s,
                "horizon": s.horizon,
                "image_hz": s.image_hz,
                "rate_hz": s.rate_hz,
            },
        }

    @property
    def vocab(self) -> list[str]:
        return list(self.tokenizer.vocab)

    def encode_instructions(self, instructions: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Strings -> (tokens (N, L) int64, token_mask (N, L) bool)."""
        tokens, mask = self.tokenizer.encode(instructions, self.model_cfg.max_instruction_tokens)
        device = self.step_ends.device
        return tokens.to(device), mask.to(device)

    def encode_prefix(
        self, images: torch.Tensor, tokens: torch.Tensor, token_mask: torch.Tensor
    ) -> Prefix:
        """The slow visual-language tokens E: (B, N, d) + mask; computed once per chunk."""
        return self.prefix_encoder(images, tokens, token_mask)

    def force_tokens(self, force: torch.Tensor, force_mask: torch.Tensor) -> torch.Tensor:
        """The chunk's wrench stream (B, Ls, 6A) + mask (B, Ls) -> force tokens (B, H, d), token j
        from samples <= t_j."""
        shape = (force.shape[0], self.stream.length, self.force_dim)
        if tuple(force.shape) != shape:
            raise ValueError(
                f"the chunk's wrench stream must be (B, Ls, 6A) = {shape}, got {tuple(force.shape)}"
            )
        return self.force_encoder.stream(force, force_mask)[:, self.step_ends]

    def context(
        self, prefix: Prefix, state: torch.Tensor, force: torch.Tensor, force_mask: torch.Tensor
    ) -> Context:
        """The state and force tokens through the causal layers (see the module doc); once
        per (re-)generation."""
        b = state.shape[0]
        if state.shape != (b, self.state_dim) or prefix.batch_size != b:
            raise ValueError(
                f"state must be (B, {self.state_dim}) with a prefix of the same batch, got "
                f"{tuple(state.shape)} and a prefix of {prefix.batch_size}"
            )
        fast = self.force_tokens(force, force_mask) + self.step_embedding + self.type_embedding[1]
        x = torch.cat([(self.state_in(state) + self.type_embedding[0])[:, None], fast], dim=1)
        keys = []
        for block in self.blocks:
            h = block.norm_self(x)
            keys.append(h)
            x = block(x, h, h, self.context_mask, prefix)
        return Context(keys, self.force_norm(x[:, 1:]))

    def velocity_with_context(
        self, prefix: Prefix, context: Context, x_tau: torch.Tensor, tau: torch.Tensor | float
    ) -> torch.Tensor:
        """v(x_tau, tau | E, S_t, force tokens) (B, H, Da); step j sees force tokens <= j and
        action tokens <= j."""
        b = x_tau.shape[0]
        if x_tau.shape != (b, self.horizon, self.action_dim):
            raise ValueError(
                f"x_tau must be (B, H, Da) = ({b}, {self.horizon}, {self.action_dim}), "
                f"got {tuple(x_tau.shape)}"
            )
        if not torch.is_tensor(tau) or tau.ndim == 0:
            tau = torch.as_tensor(tau, dtype=x_tau.dtype, device=x_tau.device).expand(b)
        time = flow_time_embedding(self.time_mlp, tau, self.d_model)
        x = self.action_in(x_tau) + time[:, None] + self.step_embedding + self.type_embedding[2]
        for block, keys in zip(self.blocks, context.keys, strict=True):
            h = block.norm_self(x)
            x = block(x, h, torch.cat([keys, h], dim=1), self.action_mask, prefix)
        return self.head(self.norm(x))

    def virtual_targets(self, context: Context) -> torch.Tensor:
        """(B, H, 9A) the predicted virtual target of each step, relative to S_t,
        normalized pose channels."""
        return self.virtual_target_head(context.force)

    @staticmethod
    def _check_mode(mode: str) -> None:
        if mode != "conditioned":
            raise ValueError(
                f"the {ARCHITECTURE} policy always reads the measured wrench (mode "
                f"'conditioned'); it has no force-agnostic mode, got mode {mode!r}"
            )

    def velocity(
        self,
        prefix: Prefix,
        state: torch.Tensor,
        force: torch.Tensor,
        force_mask: torch.Tensor,
        x_tau: torch.Tensor,
        tau: torch.Tensor | float,
        mode: str = "conditioned",
    ) -> torch.Tensor:
        """v(x_tau, tau | E, S_t, stream) (B, H, Da): the teacher's signature
        (fdl.models.flow.flow_loss)."""
        self._check_mode(mode)
        return self.velocity_with_context(
            prefix, self.context(prefix, state, force, force_mask), x_tau, tau
        )

    @torch.no_grad()
    def sample(
        self,
        prefix: Prefix,
        state: torch.Tensor,
        force_history: tuple[torch.Tensor, torch.Tensor],
        eps: torch.Tensor,
        mode: str = "conditioned",
    ) -> torch.Tensor:
        """A normalized relative chunk (B, H, Da) by flow.sample_steps Euler steps from eps:
        deterministic given (prefix, state, stream, eps)."""
        self._check_mode(mode)
        b = state.shape[0]
        if eps.shape != (b, self.horizon, self.action_dim):
            raise ValueError(
                f"eps must be (B, H, Da) = ({b}, {self.horizon}, {self.action_dim}), got "
                f"{tuple(eps.shape)}"
            )
        context = self.context(prefix, state, *force_history)
        return euler_sample(
            lambda x, tau: self.velocity_with_context(prefix, context, x, tau),
            eps,
            int(self.flow_cfg.sample_steps),
        )

    def losses(
        self,
        batch: dict[str, torch.Tensor],
        generator: torch.Generator | None = None,
        prefix: Prefix | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(flow-matching loss, virtual-target loss) on a batch
        (fdl.methods.implicit_rdp.chunk_data), from one context pass.

        Teacher forcing: the stream holds the wrench recorded over the chunk's own window."""
        if prefix is None:
            prefix = self.encode_prefix(batch["images"], batch["tokens"], batch["token_mask"])
        context = self.context(prefix, batch["state"], batch["force"], batch["force_mask"])
        flow = flow_matching_loss(
            lambda x, tau: self.velocity_with_context(prefix, context, x, tau),
            batch["actions"],
            batch["action_mask"],
            self.flow_cfg,
            generator,
        )
        return flow, masked_mse(
            self.virtual_targets(context), batch["virtual_target"], batch["action_mask"]
        )
