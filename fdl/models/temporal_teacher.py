"""The temporal force-conditioned flow-matching teacher T_theta and its
force-agnostic mode T_theta,phi.

    teacher = TemporalTeacher.from_config(cfg, vocab, n_arms, n_cameras)
    prefix = teacher.encode_prefix(images (B, C, 3, S, S) uint8, tokens (B, L), token_mask (B, L))
    v = teacher.velocity(prefix, state (B, Ds), force (B, T, DA) | None, force_mask (B, T) | None,
                         x_tau (B, H, Da), tau (B,), mode) -> (B, H, Da)
    out = teacher.output(...same...) -> ExpertOutput(velocity (B, H, Da), hidden (B, H, d))
    torques = teacher.predict_torques(out.hidden) -> (B, H, 7A)   # model.torque_head (TA-VLA) only
    chunk = teacher.sample(prefix, state, (force, force_mask) | None, eps (B, H, Da), mode)
        -> (B, H, Da)

Modes: "conditioned" feeds the force encoder's token z_t^F = E(F_t); "agnostic" (the wrench history
is unavailable: force must be None) feeds the learned null token z_nullF instead and adds the pose
adapter's output. phi = {null_force, adapter.*} is used only in "agnostic"; everything else is
theta. A measured zero history (zeros, mask True) is a conditioned input, not the agnostic one. The
no_force_vla teacher (model.force_encoder = none) has no force token in either mode; its agnostic
mode is the adapter alone. All tensors are in normalized coordinates; `teacher.normalizer` holds the
statistics and travels in every checkpoint.

The force history holds model.force_signal: the TCP wrench (D = 6 per arm) or, for TA-VLA, the
external joint torques J(q)^T w (D = 7 per arm); the normalizer's wrench statistics are then those
of the torques. Either way it reaches the network only as the one token in the action expert's
suffix, never the prefix. With model.torque_head a linear head reads the action tokens' final hidden
states and predicts the (normalized) joint torques at the chunk's step times, an auxiliary output
trained in stage 1 and unused at deployment.
"""

from __future__ import annotations

import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn

from fdl.config.schema import AdapterConfig, FlowConfig, ModelConfig
from fdl.conventions.layout import FORCE_PER_ARM, PER_ARM, pose_indices
from fdl.conventions.normalizer import Normalizer
from fdl.models.action_expert import ActionExpert, ExpertOutput
from fdl.models.adapter import PoseAdapter
from fdl.models.flow import euler_sample, guided_euler_sample
from fdl.models.force_encoders import build_force_encoder
from fdl.models.language import InstructionTokenizer
from fdl.models.prefix import Prefix, PrefixEncoder

MODES = ("conditioned", "agnostic")


def _section(value, schema) -> DictConfig:
    """A config section (DictConfig, dataclass or plain dict) validated against its
    schema dataclass."""
    return OmegaConf.merge(OmegaConf.structured(schema), value)


class TemporalTeacher(nn.Module):
    def __init__(self, model, flow, adapter, vocab: list[str], n_arms: int, n_cameras: int):
        super().__init__()
        m = self.model_cfg = _section(model, ModelConfig)
        self.flow_cfg = _section(flow, FlowConfig)
        self.adapter_cfg = _section(adapter, AdapterConfig)
        self.tokenizer = InstructionTokenizer(vocab)
        self.n_arms, self.n_cameras, self.horizon = int(n_arms), int(n_cameras), int(m.horizon)
        self.state_dim = self.action_dim = PER_ARM * self.n_arms
        self.force_signal = m.force_signal
        # channels of a force-history step
        self.force_dim = FORCE_PER_ARM[self.force_signal] * self.n_arms
        self.force_kind = m.force_encoder
        self.normalizer = Normalizer(self.state_dim, self.action_dim, self.force_dim)
        self.prefix_encoder = PrefixEncoder(
            self.n_cameras,
            len(self.tokenizer),
            m.d_model,
            m.n_heads,
            m.prefix_layers,
            list(m.vision_channels),
            m.vision_tokens,
            m.max_instruction_tokens,
            m.dropout,
        )
        self.force_encoder = build_force_encoder(m, self.force_dim)
        self.expert = ActionExpert(
            self.state_dim,
            self.action_dim,
            self.horizon,
            m.d_model,
            m.n_heads,
            m.expert_layers,
            m.dropout,
        )
        # part of theta
        self.torque_head = nn.Linear(m.d_model, self.force_dim) if m.torque_head else None
        # phi: used only in the agnostic mode
        self.null_force = (
            nn.Parameter(torch.randn(m.d_model) * 0.02) if self.force_encoder is not None else None
        )
        self.adapter = PoseAdapter(
            m.d_model, self.adapter_cfg.rank, pose_indices(self.n_arms), self.action_dim
        )
        self.register_buffer(
            "pose_index",
            torch.tensor(pose_indices(self.n_arms), dtype=torch.long),
            persistent=False,
        )

    @classmethod
    def from_config(
        cls, cfg: DictConfig, vocab: list[str], n_arms: int, n_cameras: int
    ) -> TemporalTeacher:
        """From a full run config (its model, flow and adapter sections)."""
        return cls(cfg.model, cfg.flow, cfg.adapter, vocab, n_arms, n_cameras)

    def spec(self) -> dict:
        """The constructor arguments as plain containers: TemporalTeacher(**teacher.spec()) rebuilds
        the architecture."""
        return {
            "model": OmegaConf.to_container(self.model_cfg),
            "flow": OmegaConf.to_container(self.flow_cfg),
            "adapter": OmegaConf.to_container(self.adapter_cfg),
            "vocab": self.vocab,
            "n_arms": self.n_arms,
            "n_cameras": self.n_cameras,
        }

    @property
    def vocab(self) -> list[str]:
        """The instruction vocabulary (plain strings, as stored in checkpoints)."""
        return list(self.tokenizer.vocab)

    # --- parameter groups -------------------------------------------------------------------------
    def phi_named_parameters(self) -> list[tuple[str, nn.Parameter]]:
        """phi = {null_force, adapter.w_in, adapter.w_out} (the null token is absent for
        force_encoder = none)."""
        named = [("null_force", self.null_force)] if self.null_force is not None else []
        return named + [(f"adapter.{n}", p) for n, p in self.adapter.named_parameters()]

    def phi_parameters(self) -> list[nn.Parameter]:
        return [p for _, p in self.phi_named_parameters()]

    def theta_named_parameters(self) -> list[tuple[str, nn.Parameter]]:
        phi = {id(p) for p in self.phi_parameters()}
        return [(n, p) for n, p in self.named_parameters() if id(p) not in phi]

    # --- inputs -----------------------------------------------------------------------------------
    def encode_instructions(self, instructions: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Strings -> (tokens (N, L) int64, token_mask (N, L) bool) with
        L = model.max_instruction_tokens."""
        tokens, mask = self.tokenizer.encode(instructions, self.model_cfg.max_instruction_tokens)
        device = self.pose_index.device
        return tokens.to(device), mask.to(device)

    def encode_prefix(
        self, images: torch.Tensor, tokens: torch.Tensor, token_mask: torch.Tensor
    ) -> Prefix:
        """The visual-language prefix E: tokens (B, N, d), mask (B, N); compute once
        per query and reuse."""
        return self.prefix_encoder(images, tokens, token_mask)

    def force_token(
        self,
        force: torch.Tensor | None,
        force_mask: torch.Tensor | None,
        mode: str,
        batch_size: int,
    ) -> torch.Tensor | None:
        """The token in the force slot (B, d): E(F_t) (conditioned), z_nullF (agnostic) or None
        (no force encoder)."""
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if mode == "agnostic":
            if force is not None or force_mask is not None:
                raise ValueError(
                    "mode 'agnostic' means the wrench history is unavailable: pass force=None "
                    "(a measured zero wrench is a conditioned input)"
                )
            return None if self.null_force is None else self.null_force.expand(batch_size, -1)
        if self.force_encoder is None:
            return None  # no_force_vla: the wrench history is not an input
        if force is None or force_mask is None:
            raise ValueError(
                "mode 'conditioned' needs the wrench history (force, force_mask); "
                "use mode 'agnostic' when it is unavailable"
            )
        if force.shape[0] != batch_size:
            raise ValueError(
                f"the wrench history has batch size {force.shape[0]}, the state {batch_size}"
            )
        return self.force_encoder(force, force_mask)

    # --- flow -------------------------------------------------------------------------------------
    def output_with_token(
        self,
        prefix: Prefix,
        state: torch.Tensor,
        force_token: torch.Tensor | None,
        x_tau: torch.Tensor,
        tau: torch.Tensor | float,
        adapter: bool,
    ) -> ExpertOutput:
        """The flow velocity (B, H, Da) with an explicit force-slot token (`adapter` adds the pose
        adapter) and the action tokens' final hidden states (B, H, d)."""
        if not torch.is_tensor(tau) or tau.ndim == 0:
            tau = torch.as_tensor(tau, dtype=x_tau.dtype, device=x_tau.device).expand(
                x_tau.shape[0]
            )
        out = self.expert(prefix, state, force_token, x_tau, tau)
        return ExpertOutput(
            self.adapter(out.velocity, out.hidden) if adapter else out.velocity, out.hidden
        )

    def velocity_with_token(
        self,
        prefix: Prefix,
        state: torch.Tensor,
        force_token: torch.Tensor | None,
        x_tau: torch.Tensor,
        tau: torch.Tensor | float,
        adapter: bool,
    ) -> torch.Tensor:
        """The flow velocity (B, H, Da) of `output_with_token`."""
        return self.output_with_token(prefix, state, force_token, x_tau, tau, adapter).velocity

    def output(
        self,
        prefix: Prefix,
        state: torch.Tensor,
        force: torch.Tensor | None,
        force_mask: torch.Tensor | None,
        x_tau: torch.Tensor,
        tau: torch.Tensor | float,
        mode: str,
    ) -> ExpertOutput:
        """The velocity v(x_tau, tau | E, S_t, F_t) (B, H, Da) in mode conditioned (force given) or
        agnostic (force None), and the action tokens' final hidden states (B, H, d)."""
        token = self.force_token(force, force_mask, mode, state.shape[0])
        return self.output_with_token(prefix, state, token, x_tau, tau, adapter=mode == "agnostic")

    def velocity(
        self,
        prefix: Prefix,
        state: torch.Tensor,
        force: torch.Tensor | None,
        force_mask: torch.Tensor | None,
        x_tau: torch.Tensor,
        tau: torch.Tensor | float,
        mode: str,
    ) -> torch.Tensor:
        """v(x_tau, tau | E, S_t, F_t) (B, H, Da) of `output`."""
        return self.output(prefix, state, force, force_mask, x_tau, tau, mode).velocity

    def predict_torques(self, hidden: torch.Tensor) -> torch.Tensor:
        """The auxiliary output (model.torque_head): normalized joint torques (B, H, 7A) at the
        chunk's step times from the action tokens' final hidden states (B, H, d)."""
        if self.torque_head is None:
            raise ValueError(
                "this teacher has no torque head: train it with model.torque_head=true "
                "(baselines/ta_vla)"
            )
        return self.torque_head(hidden)

    @torch.no_grad()
    def sample(
        self,
        prefix: Prefix,
        state: torch.Tensor,
        force_history: tuple[torch.Tensor, torch.Tensor] | None,
        eps: torch.Tensor,
        mode: str,
    ) -> torch.Tensor:
        """A normalized relative action chunk (B, H, Da): Euler from tau = 1 (x = eps) to 0,
        flow.sample_steps steps.

        force_history = (force (B, T, 6A), force_mask (B, T)) or None (required in mode agnostic).
        Deterministic given eps: the same (prefix, state, history, eps) give the same chunk.
        """
        force, force_mask = (None, None) if force_history is None else force_history
        b = state.shape[0]
        if eps.shape != (b, self.horizon, self.action_dim):
            raise ValueError(
                f"eps must be (B, H, Da) = ({b}, {self.horizon}, {self.action_dim}), got "
                f"{tuple(eps.shape)}"
            )
        # once: it does not depend on tau
        token = self.force_token(force, force_mask, mode, b)
        use_adapter = mode == "agnostic"
        return euler_sample(
            lambda x, tau: self.velocity_with_token(prefix, state, token, x, tau, use_adapter),
            eps,
            int(self.flow_cfg.sample_steps),
        )

    def sample_guided(
        self,
        prefix: Prefix,
        state: torch.Tensor,
        force_history: tuple[torch.Tensor, torch.Tensor] | None,
        eps: torch.Tensor,
        mode: str,
        target: torch.Tensor,
        weights: torch.Tensor,
        max_guidance: float,
    ) -> torch.Tensor:
        """`sample` guided towards the committed `target` (B, H, Da) under the soft mask `weights`
        (B, H) (real-time chunking, fdl.models.flow.guided_euler_sample); max_guidance = 0 gives
        `sample`'s chunk."""
        force, force_mask = (None, None) if force_history is None else force_history
        b = state.shape[0]
        with torch.no_grad():
            token = self.force_token(force, force_mask, mode, b)
        use_adapter = mode == "agnostic"
        return guided_euler_sample(
            lambda x, tau: self.velocity_with_token(prefix, state, token, x, tau, use_adapter),
            eps,
            int(self.flow_cfg.sample_steps),
            target,
            weights,
            max_guidance,
        )

    @torch.no_grad()
    def sample_pair(
        self,
        prefix: Prefix,
        state: torch.Tensor,
        force_history: tuple[torch.Tensor, torch.Tensor],
        eps: torch.Tensor,
        reference_history: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(cond, ref) chunks (B, H, Da) from shared prefix, state and eps, run as ONE batch of 2B.

        cond = sample(..., force_history, eps, "conditioned"); ref = sample(..., None, eps,
        "agnostic"), or, with `reference_history` (the zero_wrench_query ablation), the conditioned
        mode on that history. The first half of the batch never sees the adapter, the second
        only in agnostic mode.
        """
        b = state.shape[0]
        cond_token = self.force_token(*force_history, "conditioned", b)
        if reference_history is None:
            ref_token = self.force_token(None, None, "agnostic", b)
        else:
            ref_token = self.force_token(*reference_history, "conditioned", b)
        token = None if cond_token is None else torch.cat([cond_token, ref_token])
        prefix2, state2 = Prefix.cat([prefix, prefix]), torch.cat([state, state])
        adapted = torch.zeros(2 * b, dtype=torch.bool, device=state.device)
        adapted[b:] = reference_history is None

        def velocity(x, tau):
            out = self.expert(prefix2, state2, token, x, tau)
            return torch.where(
                adapted[:, None, None], self.adapter(out.velocity, out.hidden), out.velocity
            )

        both = euler_sample(velocity, torch.cat([eps, eps]), int(self.flow_cfg.sample_steps))
        return both[:b], both[b:]


def random_batch(
    teacher: TemporalTeacher,
    batch_size: int,
    image_size: int = 16,
    history: int = 11,
    generator: torch.Generator | None = None,
) -> dict[str, torch.Tensor]:
    """A random batch in the datamodule's contract for this teacher (tests and benchmarks)."""
    g, b, h = generator, batch_size, teacher.horizon
    n_words = len(teacher.tokenizer)
    max_len = teacher.model_cfg.max_instruction_tokens
    lengths = torch.randint(1, max_len + 1, (b,), generator=g)
    token_mask = torch.arange(max_len)[None, :] < lengths[:, None]
    force_mask = (
        torch.arange(history)[None, :] >= torch.randint(0, history, (b,), generator=g)[:, None]
    )
    action_mask = torch.arange(h)[None, :] < torch.randint(1, h + 1, (b,), generator=g)[:, None]
    return {
        "images": torch.randint(
            0,
            256,
            (b, teacher.n_cameras, 3, image_size, image_size),
            generator=g,
            dtype=torch.uint8,
        ),
        "tokens": torch.randint(1, n_words, (b, max_len), generator=g) * token_mask,
        "token_mask": token_mask,
        "state": torch.randn(b, teacher.state_dim, generator=g),
        "force": torch.randn(b, history, teacher.force_dim, generator=g) * force_mask[..., None],
        "force_mask": force_mask,
        "actions": torch.randn(b, h, teacher.action_dim, generator=g),
        "action_mask": action_mask,
        "episode": torch.zeros(b, dtype=torch.long),
        "time": torch.zeros(b),
        "contact_force": torch.zeros(b),
        **(
            {"future_force": torch.randn(b, h, teacher.force_dim, generator=g)}
            if teacher.torque_head is not None
            else {}
        ),
    }
