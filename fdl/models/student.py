"""The correction student (docs/architecture.md sec. 4 "Student", paper Eq. 11-13): reference + force history -> corrections.

    student = CorrectionStudent(StudentConfig(d_model=64, ...), n_arms=A, d_prefix=d_E)
    dF_hat, dD_hat = student(context, force, force_mask, state, reference, timing)
        context    Prefix: pooled prefix E_bar_k tokens (B, N, d_E), mask (B, N) bool (>= 1 valid token per row)
        force      (B, T, 6A) recent wrench history (normalized, oldest first), force_mask (B, T) bool
        state      (B, 10A) normalized current state S_t
        reference  (B, K, 9A) A_k^ref(t_1..t_K): the stored reference interpolated at the K correction step
                   times (fdl.conventions.timing.interpolate_chunk), normalized pose channels
        timing     (B, 2) xi_{t,k} = [cache age t - t_k (s), interpolation phase] (fdl.data.schedule)
        -> dF_hat, dD_hat (B, K, 9A) force and delay corrections in normalized pose coordinates

Tokens (width d, each plus a learned type embedding): Z_ctx (context_tokens of them), u_F, P_S(S_t),
P_A(vec A_ref(t_1:K)), P_xi(xi), q_corr, in that order.
  Z_ctx: attention pooling with learned queries. The pooled prefix is projected to d (Linear + LayerNorm),
         `context_tokens` learned queries attend to it under its validity mask (padded prefix tokens are
         never read), then a feed-forward; a Perceiver-style read-out whose cost does not grow with d_E.
  u_F:   a CausalTCN (the teacher's E_T^F architecture, own weights) over the wrench history.
  P_S, P_A: linear maps; P_xi: a 2-layer MLP (2 numbers need a nonlinearity to become a useful token).
Phi: n_layers pre-norm SelfAttentionBlocks over all tokens (bidirectional) and a final LayerNorm; its
output at q_corr feeds the heads. The two evaluations of Phi (Eq. 12-13) share weights and run as ONE
batched call of batch 2B: rows 0..B-1 see every token -> W_force -> dF_hat; rows B..2B-1 have the force
token masked out as an attention key in every layer AND its content replaced by zeros (type embedding
only), so dD_hat is exactly independent of the wrench history (bitwise, whatever the attention kernel)
and the delay loss sends no gradient into the force encoder.
heads = "single" (single_head ablation): one pass over all tokens and one head W_force predicting the
SUM dF + dD; it is returned as dF_hat with dD_hat = zeros, so the executor's composition
P(A_ref) + dF_hat + dD_hat is unchanged and the stage-3 loss for this variant is l(dF_hat, dF + dD).

Inference (eval mode under torch.no_grad / inference_mode) runs a fused path (_FusedStudent): the same
function, equal to the module-by-module path up to float rounding, with the weights precomputed into
fewer and larger ops (about a third of the module path's latency at batch 1 on one CPU thread;
`fdl bench student`). Training and anything with autograd use the module path.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict
from math import isfinite
from operator import attrgetter

import torch
import torch.nn.functional as F
from torch import nn

from fdl.config.schema import StudentConfig
from fdl.conventions.layout import PER_ARM, POSE_PER_ARM, WRENCH_PER_ARM
from fdl.models.force_encoders import CausalTCN, _check_history
from fdl.models.prefix import Attention, FeedForward, Prefix, SelfAttentionBlock

TOKEN_TYPES = ("context", "force", "state", "reference", "timing", "query")
N_TIMING = 2


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters (optionally only those with requires_grad)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


class CorrectionStudent(nn.Module):
    def __init__(self, config: StudentConfig | Mapping | None, n_arms: int, d_prefix: int):
        super().__init__()
        cfg = self.config = config if isinstance(config, StudentConfig) else StudentConfig.from_mapping(config or {})
        self.n_arms, self.d_prefix = int(n_arms), int(d_prefix)
        self.state_dim, self.pose_dim, self.wrench_dim = PER_ARM * n_arms, POSE_PER_ARM * n_arms, WRENCH_PER_ARM * n_arms
        self.k_steps, self.d_model = cfg.K, cfg.d_model
        d, c = cfg.d_model, cfg.context_tokens
        self.force_slot = c  # token index of u_F
        self.n_tokens = c + 5  # Z_ctx, u_F, state, reference, timing, q_corr

        self.context_in = nn.Sequential(nn.Linear(d_prefix, d), nn.LayerNorm(d))
        self.context_queries = nn.Parameter(torch.randn(c, d) * 0.02)
        self.context_attn = Attention(d, cfg.n_heads, cfg.dropout)
        self.context_norm, self.context_ff = nn.LayerNorm(d), FeedForward(d, cfg.dropout)
        self.force_encoder = CausalTCN(self.wrench_dim, d, cfg.tcn_channels, cfg.tcn_kernel_size,
                                       list(cfg.tcn_dilations), cfg.dropout)
        self.state_in = nn.Linear(self.state_dim, d)
        self.reference_in = nn.Linear(cfg.K * self.pose_dim, d)
        self.timing_in = nn.Sequential(nn.Linear(N_TIMING, d), nn.GELU(), nn.Linear(d, d))
        self.type_embedding = nn.Parameter(torch.randn(len(TOKEN_TYPES), d) * 0.02)
        self.q_corr = nn.Parameter(torch.randn(d) * 0.02)
        self.blocks = nn.ModuleList(SelfAttentionBlock(d, cfg.n_heads, cfg.dropout) for _ in range(cfg.n_layers))
        self.norm = nn.LayerNorm(d)
        self.force_head = nn.Linear(d, cfg.K * self.pose_dim)  # W_force (the sum's head when heads = single)
        self.delay_head = nn.Linear(d, cfg.K * self.pose_dim) if cfg.heads == "separate" else None  # W_delay
        self._fused = None  # the inference re-expression of the weights (_FusedStudent), built on first use
        self.register_load_state_dict_post_hook(_drop_fused)

    def spec(self) -> dict:
        """Constructor arguments as plain containers: CorrectionStudent(**student.spec()) rebuilds the architecture."""
        config = asdict(self.config)
        config["tcn_dilations"] = list(config["tcn_dilations"])
        return {"config": config, "n_arms": self.n_arms, "d_prefix": self.d_prefix}

    # --- tokens -----------------------------------------------------------------------------------
    def _check(self, context: Prefix, force, force_mask, state, reference, timing) -> int:
        b = state.shape[0]
        tokens, mask = context
        n = tokens.shape[1]
        for name, x, shape in (("state", state, (b, self.state_dim)), ("reference", reference, (b, self.k_steps,
                                                                                                 self.pose_dim)),
                               ("timing", timing, (b, N_TIMING)), ("context.tokens", tokens, (b, n, self.d_prefix)),
                               ("context.mask", mask, (b, n))):
            if x.shape != shape:
                raise ValueError(f"student input {name} must be {shape}, got {tuple(x.shape)}")
        if force.shape[0] != b:
            raise ValueError(f"the wrench history has batch size {force.shape[0]}, the state {b}")
        if mask.dtype != torch.bool or not bool(mask.any() if b == 1 else mask.any(dim=1).all()):
            raise ValueError("context.mask must be bool with at least one valid prefix token per row")
        return b

    def context_tokens(self, context: Prefix) -> torch.Tensor:
        """Pooled prefix (B, N, d_E) + mask -> Z_ctx (B, context_tokens, d) by masked attention pooling."""
        kv = self.context_in(context.tokens)
        q = self.context_queries.expand(kv.shape[0], -1, -1)
        z = q + self.context_attn(q, kv, context.mask)
        return z + self.context_ff(self.context_norm(z))

    def tokens(self, context: Prefix, force: torch.Tensor, force_mask: torch.Tensor, state: torch.Tensor,
               reference: torch.Tensor, timing: torch.Tensor) -> torch.Tensor:
        """The conditioning set C_t and q_corr with type embeddings: (B, n_tokens, d), u_F at `force_slot`."""
        b = self._check(context, force, force_mask, state, reference, timing)
        te = self.type_embedding
        parts = [self.context_tokens(context) + te[0],
                 (self.force_encoder(force, force_mask) + te[1])[:, None],
                 (self.state_in(state) + te[2])[:, None],
                 (self.reference_in(reference.flatten(1)) + te[3])[:, None],
                 (self.timing_in(timing) + te[4])[:, None],
                 (self.q_corr + te[5]).expand(b, 1, -1)]
        return torch.cat(parts, dim=1)

    def mask_force(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mask_F(C_t): the force slot's content replaced by its type embedding alone, and the key mask (B, L)."""
        s = self.force_slot
        blank = self.type_embedding[1].expand(tokens.shape[0], 1, -1)
        masked = torch.cat([tokens[:, :s], blank, tokens[:, s + 1:]], dim=1)
        key_mask = torch.ones(tokens.shape[:2], dtype=torch.bool, device=tokens.device)
        key_mask[:, s] = False
        return masked, key_mask

    # --- Phi and the heads ------------------------------------------------------------------------
    def phi(self, tokens: torch.Tensor, key_mask: torch.Tensor | None = None) -> torch.Tensor:
        """One evaluation of the shared attention module: (B, L, d), key mask (B, L) | None -> q_corr output (B, d)."""
        x = tokens
        for block in self.blocks:
            x = block(x, key_mask)
        return self.norm(x[:, -1])

    def _head(self, head: nn.Linear, h: torch.Tensor) -> torch.Tensor:
        return head(h).view(h.shape[0], self.k_steps, self.pose_dim)

    def forward(self, context: Prefix, force: torch.Tensor, force_mask: torch.Tensor, state: torch.Tensor,
                reference: torch.Tensor, timing: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (dF_hat, dD_hat), each (B, K, 9A); both passes of Phi in one batched call (see the module doc).

        In eval mode without autograd (torch.no_grad / inference_mode) this runs the fused inference path
        (_FusedStudent: the same function in fewer, larger ops); otherwise the module-by-module path below.
        """
        if not (self.training or torch.is_grad_enabled()):
            fused = self.fused()
            if fused is not None and fused.dtype == state.dtype and fused.device == state.device:
                return fused(self, context, force, force_mask, state, reference, timing)
        tokens = self.tokens(context, force, force_mask, state, reference, timing)
        if self.delay_head is None:
            total = self._head(self.force_head, self.phi(tokens))
            return total, torch.zeros_like(total)
        b = tokens.shape[0]
        masked, delay_keys = self.mask_force(tokens)
        key_mask = torch.cat([torch.ones_like(delay_keys), delay_keys])
        h = self.phi(torch.cat([tokens, masked]), key_mask)
        return self._head(self.force_head, h[:b]), self._head(self.delay_head, h[b:])

    def forward_separate(self, context: Prefix, force: torch.Tensor, force_mask: torch.Tensor, state: torch.Tensor,
                         reference: torch.Tensor, timing: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The same outputs as `forward` with the two passes of Phi run one after the other (reference/tests)."""
        if self.delay_head is None:
            return self.forward(context, force, force_mask, state, reference, timing)
        tokens = self.tokens(context, force, force_mask, state, reference, timing)
        masked, delay_keys = self.mask_force(tokens)
        return self._head(self.force_head, self.phi(tokens)), self._head(self.delay_head, self.phi(masked, delay_keys))

    # --- the fused inference path -----------------------------------------------------------------
    def fused(self) -> _FusedStudent | None:
        """The fused inference weights, rebuilt whenever a parameter changed in place (its version counter),
        after load_state_dict and after .to()/.float()/...; call `drop_fused()` after any other change.
        None (the module path is used) when the parameters are inference tensors, which have no version."""
        fused = self.__dict__.get("_fused")
        try:
            if fused is None or fused.version != sum(map(_VERSION, fused.params)):
                fused = self._fused = _FusedStudent(self)
        except RuntimeError:  # parameters created under torch.inference_mode
            return None
        return fused

    def drop_fused(self) -> None:
        self._fused = None

    def _apply(self, *args, **kwargs):
        self._fused = None
        return super()._apply(*args, **kwargs)

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_fused"] = None  # derived; never pickled or deep-copied
        return state


def _drop_fused(module: CorrectionStudent, incompatible_keys) -> None:
    module._fused = None


_S = 0.7071067811865476  # 1 / sqrt(2)
_VERSION = attrgetter("_version")  # a tensor's in-place modification counter


def _erf_gelu(x: torch.Tensor) -> torch.Tensor:
    """x + x erf(x) = sqrt(2) gelu(sqrt(2) x): GELU with its scales folded into the neighbouring weights."""
    return torch.addcmul(x, x, torch.erf(x))


def _tcn_steps(steps: int, kernel_size: int, dilations: list[int]) -> list[list[int]]:
    """History steps at which the TCN's residual stream is needed for the feature of the last step: entry l for
    the input of residual layer l (entry 0: every step, as the input projection is per step), the last [T - 1]."""
    need = [[steps - 1]]
    for dilation in reversed(dilations):
        taps = {t - j * dilation for t in need[0] for j in range(kernel_size)}
        need.insert(0, sorted(s for s in taps if s >= 0))
    need[0] = list(range(steps))
    return need


def _causal_conv_matrix(weight: torch.Tensor, dilation: int, inputs: list[int], outputs: list[int]) -> torch.Tensor:
    """A left-padded dilated Conv1d (weight (C_out, C_in, k)) as one matrix on time-major flattened sequences
    known at the steps `inputs`, evaluated at the steps `outputs`: (len(inputs) * C_in) -> (len(outputs) * C_out)."""
    c_out, c_in, k = weight.shape
    row = {s: i for i, s in enumerate(inputs)}
    big = weight.new_zeros(len(inputs) * c_in, len(outputs) * c_out)
    for col, t in enumerate(outputs):
        for j in range(k):
            s = t - (k - 1 - j) * dilation
            if s >= 0:
                big[row[s] * c_in:(row[s] + 1) * c_in, col * c_out:(col + 1) * c_out] += weight[:, :, j].T
    return big


class _FusedStudent:
    """CorrectionStudent.forward for inference, re-expressed with precomputed weights (no autograd, eval mode).

    The same function as the module-by-module path up to float rounding (tests/test_student.py compares them):
      - Z_ctx: the learned queries are constants, so their projection folds into the key weights (scores =
        LN(P_ctx E) @ A, the key bias dropped as softmax-invariant) and the value and output projections fold
        into one (d_model * n_heads, d_model) matrix applied to the attention-pooled normalized prefix.
      - u_F: the TCN on the flattened history (T * channels): each causal dilated conv is one matmul with a
        block-Toeplitz matrix built per history length T, evaluated only at the steps the feature of the last
        step depends on (T = 11, dilations 1, 2, 4: 11 -> 6 -> 3 -> 1 steps).
        The residual stream is carried scaled by 1/sqrt(2) so that every GELU is erf + addcmul.
      - P_S, P_A and the first timing layer are one block-diagonal matmul; type embeddings sit in the biases.
      - Phi: fused qkv; both passes as one batch of 2B (the delay rows' force slot is the type embedding
        alone, selected by torch.where, and masked as a key: dD_hat stays exactly independent of the wrench);
        the last block computes only the q_corr row.
    Weights are composed in float64 and stored in the parameters' dtype and device.
    """

    def __init__(self, student: CorrectionStudent):
        cfg = student.config
        self.params = list(student.parameters())
        self.version = sum(map(_VERSION, self.params))
        first = self.params[0]
        self.dtype, self.device = first.dtype, first.device
        d, h = cfg.d_model, cfg.n_heads
        self.d, self.heads, self.n_ctx, self.slot = d, h, cfg.context_tokens, student.force_slot
        self.k_steps, self.pose_dim, self.wrench_dim = student.k_steps, student.pose_dim, student.wrench_dim
        self.state_dim = student.state_dim
        with torch.inference_mode(False), torch.no_grad():
            self._build(student, cfg, d, h)

    def _out(self, x: torch.Tensor) -> torch.Tensor:
        return x.to(self.dtype).contiguous()

    def _build(self, student: CorrectionStudent, cfg: StudentConfig, d: int, h: int) -> None:
        w = lambda t: t.detach().double()  # noqa: E731
        o = self._out
        te = w(student.type_embedding)
        dh, c = d // h, cfg.context_tokens

        # Z_ctx
        lin, ln = student.context_in[0], student.context_in[1]
        self.ctx_in = (o(w(lin.weight).T), o(w(lin.bias)))
        self.ctx_ln = (o(w(ln.weight)), o(w(ln.bias)), ln.eps)
        att = student.context_attn
        queries = w(student.context_queries)
        q = (queries @ w(att.q.weight).T + w(att.q.bias)).view(c, h, dh)
        wk, wv = w(att.kv.weight)[:d].view(h, dh, d), w(att.kv.weight)[d:].view(h, dh, d)
        wo = w(att.out.weight)
        scores = torch.einsum("qhe,hej->qhj", q, wk) * dh ** -0.5  # (c, h, d): query-head rows
        self.ctx_scores = o(scores.reshape(c * h, d).T)
        value_out = torch.einsum("ohe,hej->hjo", wo.view(d, h, dh), wv)  # (h, d_in, d_out)
        self.ctx_value = o(value_out.reshape(h * d, d))
        self.ctx_bias = o(queries + wo @ w(att.kv.bias)[d:] + w(att.out.bias))
        self.minus_inf = torch.tensor(float("-inf"), dtype=self.dtype, device=self.device)
        self.ctx_norm = (o(w(student.context_norm.weight)), o(w(student.context_norm.bias)), student.context_norm.eps)
        ff1, ff2 = student.context_ff[0], student.context_ff[3]
        self.ctx_ff = (o(_S * w(ff1.weight).T), o(_S * w(ff1.bias)), o(_S * w(ff2.weight).T), o(w(ff2.bias) + te[0]))

        # u_F (the matrices that depend on the history length are built per length by `tcn`)
        enc = self._encoder = student.force_encoder
        win = w(enc.inp.weight)[:, :, 0]
        wd = self.wrench_dim
        self.tcn_in = (o(_S * win[:, :wd].T), o(_S * (w(enc.inp.bias) + win[:, wd])), o(_S * w(enc.inp.bias)))
        self.tcn_channels = enc.inp.out_channels
        lin_out, ln_out = enc.out[0], enc.out[1]
        last_mix = enc.mixes[-1]
        self.tcn_out = (o(2 ** 0.5 * w(lin_out.weight).T), o(_S * (w(lin_out.weight) @ w(last_mix.weight)[:, :, 0]).T),
                        o(w(lin_out.weight) @ w(last_mix.bias) + w(lin_out.bias)))
        self.tcn_ln = (o(w(ln_out.weight)), o(w(ln_out.bias) + te[1]), ln_out.eps)
        self._tcn: dict[int, list] = {}

        # P_S, P_A, first timing layer: one block-diagonal map of cat([S_t, vec A_ref, xi])
        ds, da = student.state_dim, cfg.K * student.pose_dim
        t1, t2 = student.timing_in[0], student.timing_in[2]
        wide = torch.zeros(ds + da + 2, 3 * d, dtype=torch.float64, device=te.device)
        wide[:ds, :d] = w(student.state_in.weight).T
        wide[ds:ds + da, d:2 * d] = w(student.reference_in.weight).T
        wide[ds + da:, 2 * d:] = _S * w(t1.weight).T
        self.inputs = (o(wide), o(torch.cat([w(student.state_in.bias) + te[2], w(student.reference_in.bias) + te[3],
                                             _S * w(t1.bias)])))
        self.timing = (o(_S * w(t2.weight).T), o(w(t2.bias) + te[4]))
        self.query = o((w(student.q_corr) + te[5]).view(1, 1, d))

        # the two passes: rows B..2B-1 hold the force slot's type embedding and never attend to it
        n = student.n_tokens
        self.two_pass = student.delay_head is not None
        self.force_blank = o(te[1])
        self.blank_rows = torch.zeros(2, 1, n, 1, dtype=torch.bool, device=te.device)
        self.blank_rows[1, 0, self.slot] = True
        self.keys = torch.zeros(2, 1, 1, n, dtype=self.dtype, device=te.device)  # additive key mask
        self.keys[1, 0, 0, self.slot] = float("-inf")

        # Phi
        self.blocks = []
        for block in student.blocks:
            a, ff1, ff2 = block.attn, block.ff[0], block.ff[3]
            self.blocks.append((
                o(w(block.norm1.weight)), o(w(block.norm1.bias)), block.norm1.eps,
                o(torch.cat([w(a.q.weight), w(a.kv.weight)]).T), o(torch.cat([w(a.q.bias), w(a.kv.bias)])),
                o(w(a.out.weight).T), o(w(a.out.bias)),
                o(w(block.norm2.weight)), o(w(block.norm2.bias)), block.norm2.eps,
                o(_S * w(ff1.weight).T), o(_S * w(ff1.bias)), o(_S * w(ff2.weight).T), o(w(ff2.bias))))
        self.norm = (o(w(student.norm.weight)), o(w(student.norm.bias)), student.norm.eps)
        heads = [student.force_head] + ([student.delay_head] if self.two_pass else [])
        self.head_w = o(torch.stack([w(x.weight).T for x in heads]))  # (passes, d, K * 9A)
        self.head_b = o(torch.stack([w(x.bias) for x in heads])[:, None])  # (passes, 1, K * 9A)

    def tcn(self, steps: int) -> list:
        """Per residual layer for histories of `steps` steps (cached): (conv matrix, conv bias, columns of the
        residual stream kept (None: all), mix weight, mix bias), pruned to the steps the last one depends on."""
        layers = self._tcn.get(steps)
        if layers is None:
            enc, o, layers = self._encoder, self._out, []
            ch = enc.inp.out_channels
            need = _tcn_steps(steps, enc.convs[0].kernel_size[0], [conv.dilation[0] for conv in enc.convs])
            with torch.inference_mode(False), torch.no_grad():
                for i, (conv, mix) in enumerate(zip(enc.convs, enc.mixes, strict=True)):
                    inputs, outputs = need[i], need[i + 1]
                    big = _causal_conv_matrix(0.5 * conv.weight.detach().double(), conv.dilation[0], inputs, outputs)
                    bias = (_S * conv.bias.detach().double()).repeat(len(outputs))
                    keep = None
                    if outputs != inputs:
                        at = {s: r for r, s in enumerate(inputs)}
                        keep = torch.tensor([at[s] * ch + c for s in outputs for c in range(ch)], device=self.device)
                    layers.append((o(big), o(bias), keep, o(0.5 * mix.weight.detach().double()[:, :, 0].T),
                                   o(_S * mix.bias.detach().double())))
            self._tcn[steps] = layers
        return layers

    def __call__(self, student: CorrectionStudent, context: Prefix, force: torch.Tensor, force_mask: torch.Tensor,
                 state: torch.Tensor, reference: torch.Tensor, timing: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b = student._check(context, force, force_mask, state, reference, timing)
        d, heads, c = self.d, self.heads, self.n_ctx
        wd = self.wrench_dim
        if (force.ndim != 3 or force.shape[-1] != wd or force_mask.shape != force.shape[:2]
                or force_mask.dtype != torch.bool or not isfinite(force.sum())):  # a finite sum: all finite
            _check_history(force, force_mask, wd)  # raises, unless non-finite values sit only at padded steps

        # Z_ctx: attention pooling of the projected prefix with constant queries
        tokens = context.tokens
        n = tokens.shape[1]
        w_in, b_in = self.ctx_in
        g, beta, eps = self.ctx_ln
        kv = torch.layer_norm(torch.addmm(b_in, tokens.reshape(b * n, -1), w_in), (d,), g, beta, eps).view(b, n, d)
        scores = torch.where(context.mask[:, :, None], torch.matmul(kv, self.ctx_scores), self.minus_inf)
        pooled = torch.matmul(scores.softmax(1).transpose(1, 2), kv)  # (B, c * heads, d)
        z = torch.addmm(self.ctx_bias if b == 1 else self.ctx_bias.repeat(b, 1), pooled.view(b * c, heads * d),
                        self.ctx_value)
        g, beta, eps = self.ctx_norm
        w1, b1, w2, b2 = self.ctx_ff
        hidden = _erf_gelu(torch.addmm(b1, torch.layer_norm(z, (d,), g, beta, eps), w1))
        z_ctx = torch.addmm(z + b2, hidden, w2).view(b, c, d)

        # u_F: the TCN, scaled residual stream (B, T * channels)
        steps, ch = force.shape[1], self.tcn_channels
        w_f, b_valid, b_pad = self.tcn_in
        x = torch.where(force_mask.reshape(b * steps, 1), torch.addmm(b_valid, force.reshape(b * steps, wd), w_f), b_pad)
        x = x.view(b, steps * ch)
        layers = self.tcn(steps)
        for big, bias, keep, mix_w, mix_b in layers[:-1]:
            v = _erf_gelu(torch.addmm(bias, _erf_gelu(x), big))
            rows = b * (v.shape[1] // ch)
            res = x if keep is None else x.index_select(1, keep)
            x = torch.addmm(res.view(rows, ch), v.view(rows, ch), mix_w).add_(mix_b).view(v.shape)
        big, bias, _, _, _ = layers[-1]
        v = _erf_gelu(torch.addmm(bias, _erf_gelu(x), big))  # (B, channels): the last step only
        w_res, w_mix, b_out = self.tcn_out
        g, beta, eps = self.tcn_ln
        u_force = torch.layer_norm(torch.addmm(torch.addmm(b_out, x[:, -ch:], w_res), v, w_mix), (d,), g, beta, eps)

        # P_S, P_A, P_xi
        wide, b_wide = self.inputs
        y = torch.addmm(b_wide, torch.cat([state, reference.reshape(b, -1), timing], dim=1), wide)
        w_t, b_t = self.timing
        u_timing = torch.addmm(b_t, _erf_gelu(y[:, 2 * d:]), w_t)
        x = torch.cat([z_ctx, u_force.view(b, 1, d), y[:, :2 * d].view(b, 2, d), u_timing.view(b, 1, d),
                       self.query.expand(b, 1, d)], dim=1)  # (B, L, d)
        n_tok = x.shape[1]
        if self.two_pass:
            x = torch.where(self.blank_rows, self.force_blank, x).view(2 * b, n_tok, d)
            keys = self.keys if b == 1 else self.keys.repeat_interleave(b, dim=0)
        else:
            keys = None
        rows = x.shape[0]

        # Phi
        x = x.view(rows * n_tok, d)
        last = len(self.blocks) - 1
        for i, (g1, be1, eps1, w_qkv, b_qkv, w_o, b_o, g2, be2, eps2, w1, b1, w2, b2) in enumerate(self.blocks):
            qkv = torch.addmm(b_qkv, torch.layer_norm(x, (d,), g1, be1, eps1), w_qkv)
            q, k, v = qkv.view(rows, n_tok, 3, heads, d // heads).permute(2, 0, 3, 1, 4)
            if i == last:  # only the q_corr row feeds the heads
                q, x = q[:, :, -1:], x.view(rows, n_tok, d)[:, -1]
            att = F.scaled_dot_product_attention(q, k, v, attn_mask=keys)
            x = torch.addmm(x, att.transpose(1, 2).reshape(x.shape[0], d), w_o).add_(b_o)
            hidden = _erf_gelu(torch.addmm(b1, torch.layer_norm(x, (d,), g2, be2, eps2), w1))
            x = torch.addmm(x, hidden, w2).add_(b2)
        g, beta, eps = self.norm
        h = torch.layer_norm(x, (d,), g, beta, eps)
        shape = (b, self.k_steps, self.pose_dim)
        if not self.two_pass:
            total = torch.addmm(self.head_b[0], h, self.head_w[0]).view(shape)
            return total, torch.zeros_like(total)
        out = torch.baddbmm(self.head_b, h.view(2, b, d), self.head_w)
        return out[0].view(shape), out[1].view(shape)


def random_inputs(student: CorrectionStudent, batch_size: int, n_context: int = 8, history: int = 11,
                  generator: torch.Generator | None = None) -> dict:
    """Random inputs in the student's contract (tests and benchmarks): keyword arguments of forward()."""
    g, b = generator, batch_size
    lengths = torch.randint(1, n_context + 1, (b,), generator=g)
    context_mask = torch.arange(n_context)[None, :] < lengths[:, None]
    force_mask = torch.arange(history)[None, :] >= torch.randint(0, history, (b,), generator=g)[:, None]
    tokens = torch.randn(b, n_context, student.d_prefix, generator=g) * context_mask[..., None]
    return {
        "context": Prefix(tokens, context_mask),
        "force": torch.randn(b, history, student.wrench_dim, generator=g) * force_mask[..., None],
        "force_mask": force_mask,
        "state": torch.randn(b, student.state_dim, generator=g),
        "reference": torch.randn(b, student.k_steps, student.pose_dim, generator=g),
        "timing": torch.stack([torch.rand(b, generator=g) * 0.6, torch.rand(b, generator=g)], dim=-1),
    }
