"""The correction student's fused inference path: CorrectionStudent.forward with its
weights precomputed.

    fused = student.compile_inference()     # FusedStudent of the current weights (float64-composed)
    dF_hat, dD_hat = fused(context, force, force_mask, state, reference, timing)
        # forward's contract

Equal to the module-by-module path up to float rounding (tests/test_student.py compares them), about
a third of its latency at batch 1 on one CPU thread (`fdl bench student`). A snapshot: weights
changed afterwards are not seen, so compile again (stage-3 validation compiles once
per validation epoch).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F

from fdl.config.schema import StudentConfig
from fdl.models.force_encoders import check_history
from fdl.models.prefix import Prefix

if TYPE_CHECKING:
    from fdl.models.correction_student import CorrectionStudent

_S = 0.7071067811865476  # 1 / sqrt(2)


def _erf_gelu(x: torch.Tensor) -> torch.Tensor:
    """x + x erf(x) = sqrt(2) gelu(sqrt(2) x): GELU with its scales folded into the
    neighbouring weights."""
    return torch.addcmul(x, x, torch.erf(x))


def _tcn_steps(steps: int, kernel_size: int, dilations: list[int]) -> list[list[int]]:
    """History steps at which the TCN's residual stream is needed for the feature of the last step:
    entry l for the input of residual layer l (entry 0: every step, as the input projection is per
    step), the last [T - 1]."""
    need = [[steps - 1]]
    for dilation in reversed(dilations):
        taps = {t - j * dilation for t in need[0] for j in range(kernel_size)}
        need.insert(0, sorted(s for s in taps if s >= 0))
    need[0] = list(range(steps))
    return need


def _causal_conv_matrix(
    weight: torch.Tensor, dilation: int, inputs: list[int], outputs: list[int]
) -> torch.Tensor:
    """A left-padded dilated Conv1d (weight (C_out, C_in, k)) as one matrix on time-major flattened
    sequences known at the steps `inputs`, evaluated at the steps `outputs`:
    (len(inputs) * C_in) -> (len(outputs) * C_out)."""
    c_out, c_in, k = weight.shape
    row = {s: i for i, s in enumerate(inputs)}
    big = weight.new_zeros(len(inputs) * c_in, len(outputs) * c_out)
    for col, t in enumerate(outputs):
        for j in range(k):
            s = t - (k - 1 - j) * dilation
            if s >= 0:
                big[row[s] * c_in : (row[s] + 1) * c_in, col * c_out : (col + 1) * c_out] += weight[
                    :, :, j
                ].T
    return big


class FusedStudent:
    """CorrectionStudent.forward for inference, re-expressed with weights precomputed at
    construction (no autograd).

    The same function as the module-by-module path up to float rounding
    (tests/test_student.py compares them):
      - Z_ctx: the learned queries are constants, so their projection folds into the key weights
        (scores = LN(P_ctx E) @ A, the key bias dropped as softmax-invariant) and the value and
        output projections fold into one (d_model * n_heads, d_model) matrix applied to the
        attention-pooled normalized prefix.
      - u_F: the TCN on the flattened history (T * channels): each causal dilated conv is one matmul
        with a block-Toeplitz matrix built per history length T, evaluated only at the steps the
        feature of the last step depends on (T = 11, dilations 1, 2, 4: 11 -> 6 -> 3 -> 1 steps).
        The residual stream is carried scaled by 1/sqrt(2) so that every GELU is erf + addcmul.
      - P_S, P_A and the first timing layer are one block-diagonal matmul; type
        embeddings sit in the biases.
      - Phi: fused qkv; both passes as one batch of 2B (the delay rows' force slot is the type
        embedding alone, selected by torch.where, and masked as a key: dD_hat stays exactly
        independent of the wrench); the last block computes only the q_corr row.
    Weights are composed in float64 and stored in the parameters' dtype and device.
    """

    def __init__(self, student: CorrectionStudent):
        cfg = student.config
        self._check = student._check
        first = next(student.parameters())
        self.dtype, self.device = first.dtype, first.device
        d, h = cfg.d_model, cfg.n_heads
        self.d, self.heads, self.n_ctx, self.slot = d, h, cfg.context_tokens, student.force_slot
        self.k_steps, self.pose_dim, self.wrench_dim = (
            student.k_steps,
            student.pose_dim,
            student.wrench_dim,
        )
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
        scores = torch.einsum("qhe,hej->qhj", q, wk) * dh**-0.5  # (c, h, d): query-head rows
        self.ctx_scores = o(scores.reshape(c * h, d).T)
        value_out = torch.einsum("ohe,hej->hjo", wo.view(d, h, dh), wv)  # (h, d_in, d_out)
        self.ctx_value = o(value_out.reshape(h * d, d))
        self.ctx_bias = o(queries + wo @ w(att.kv.bias)[d:] + w(att.out.bias))
        self.minus_inf = torch.tensor(float("-inf"), dtype=self.dtype, device=self.device)
        self.ctx_norm = (
            o(w(student.context_norm.weight)),
            o(w(student.context_norm.bias)),
            student.context_norm.eps,
        )
        ff1, ff2 = student.context_ff[0], student.context_ff[3]
        self.ctx_ff = (
            o(_S * w(ff1.weight).T),
            o(_S * w(ff1.bias)),
            o(_S * w(ff2.weight).T),
            o(w(ff2.bias) + te[0]),
        )

        # u_F (the matrices that depend on the history length are built per length by `tcn`)
        enc = student.force_encoder
        self.tcn_kernel = enc.convs[0].kernel_size[0]
        self.tcn_layers = [
            (
                w(conv.weight).clone(),
                w(conv.bias).clone(),
                conv.dilation[0],
                w(mix.weight).clone(),
                w(mix.bias).clone(),
            )
            for conv, mix in zip(enc.convs, enc.mixes, strict=True)
        ]
        win = w(enc.inp.weight)[:, :, 0]
        wd = self.wrench_dim
        self.tcn_in = (
            o(_S * win[:, :wd].T),
            o(_S * (w(enc.inp.bias) + win[:, wd])),
            o(_S * w(enc.inp.bias)),
        )
        self.tcn_channels = enc.inp.out_channels
        lin_out, ln_out = enc.out[0], enc.out[1]
        last_mix = enc.mixes[-1]
        self.tcn_out = (
            o(2**0.5 * w(lin_out.weight).T),
            o(_S * (w(lin_out.weight) @ w(last_mix.weight)[:, :, 0]).T),
            o(w(lin_out.weight) @ w(last_mix.bias) + w(lin_out.bias)),
        )
        self.tcn_ln = (o(w(ln_out.weight)), o(w(ln_out.bias) + te[1]), ln_out.eps)
        self._tcn: dict[int, list] = {}

        # P_S, P_A, first timing layer: one block-diagonal map of cat([S_t, vec A_ref, xi])
        ds, da = student.state_dim, cfg.K * student.pose_dim
        t1, t2 = student.timing_in[0], student.timing_in[2]
        wide = torch.zeros(ds + da + 2, 3 * d, dtype=torch.float64, device=te.device)
        wide[:ds, :d] = w(student.state_in.weight).T
        wide[ds : ds + da, d : 2 * d] = w(student.reference_in.weight).T
        wide[ds + da :, 2 * d :] = _S * w(t1.weight).T
        self.inputs = (
            o(wide),
            o(
                torch.cat(
                    [
                        w(student.state_in.bias) + te[2],
                        w(student.reference_in.bias) + te[3],
                        _S * w(t1.bias),
                    ]
                )
            ),
        )
        self.timing = (o(_S * w(t2.weight).T), o(w(t2.bias) + te[4]))
        self.query = o((w(student.q_corr) + te[5]).view(1, 1, d))

        # the two passes: rows B..2B-1 hold the force slot's type embedding and never attend to it
        n = student.n_tokens
        self.two_pass = student.delay_head is not None
        self.blind = not student.config.force_input  # one pass on the masked row (the delay pass's)
        self.force_blank = o(te[1])
        self.blank_rows = torch.zeros(2, 1, n, 1, dtype=torch.bool, device=te.device)
        self.blank_rows[1, 0, self.slot] = True
        self.keys = torch.zeros(2, 1, 1, n, dtype=self.dtype, device=te.device)  # additive key mask
        self.keys[1, 0, 0, self.slot] = float("-inf")

        # Phi
        self.blocks = []
        for block in student.blocks:
            a, ff1, ff2 = block.attn, block.ff[0], block.ff[3]
            self.blocks.append(
                (
                    o(w(block.norm1.weight)),
                    o(w(block.norm1.bias)),
                    block.norm1.eps,
                    o(torch.cat([w(a.q.weight), w(a.kv.weight)]).T),
                    o(torch.cat([w(a.q.bias), w(a.kv.bias)])),
                    o(w(a.out.weight).T),
                    o(w(a.out.bias)),
                    o(w(block.norm2.weight)),
                    o(w(block.norm2.bias)),
                    block.norm2.eps,
                    o(_S * w(ff1.weight).T),
                    o(_S * w(ff1.bias)),
                    o(_S * w(ff2.weight).T),
                    o(w(ff2.bias)),
                )
            )
        self.norm = (o(w(student.norm.weight)), o(w(student.norm.bias)), student.norm.eps)
        heads = [student.force_head] + ([student.delay_head] if self.two_pass else [])
        self.head_w = o(torch.stack([w(x.weight).T for x in heads]))  # (passes, d, K * 9A)
        self.head_b = o(torch.stack([w(x.bias) for x in heads])[:, None])  # (passes, 1, K * 9A)

    def tcn(self, steps: int) -> list:
        """Per residual layer for histories of `steps` steps (cached): (conv matrix, conv bias,
        columns of the residual stream kept (None: all), mix weight, mix bias), pruned to the steps
        the last one depends on."""
        layers = self._tcn.get(steps)
        if layers is None:
            o, ch, layers = self._out, self.tcn_channels, []
            need = _tcn_steps(
                steps, self.tcn_kernel, [dilation for _, _, dilation, _, _ in self.tcn_layers]
            )
            with torch.inference_mode(False), torch.no_grad():
                for i, (conv_w, conv_b, dilation, mix_w, mix_b) in enumerate(self.tcn_layers):
                    inputs, outputs = need[i], need[i + 1]
                    big = _causal_conv_matrix(0.5 * conv_w, dilation, inputs, outputs)
                    bias = (_S * conv_b).repeat(len(outputs))
                    keep = None
                    if outputs != inputs:
                        at = {s: r for r, s in enumerate(inputs)}
                        keep = torch.tensor(
                            [at[s] * ch + c for s in outputs for c in range(ch)], device=self.device
                        )
                    layers.append((o(big), o(bias), keep, o(0.5 * mix_w[:, :, 0].T), o(_S * mix_b)))
            self._tcn[steps] = layers
        return layers

    def _force_token(self, force: torch.Tensor, force_mask: torch.Tensor) -> torch.Tensor:
        """u_F (B, d): the TCN on the scaled residual stream (B, T * channels)."""
        b, steps, ch, wd = force.shape[0], force.shape[1], self.tcn_channels, self.wrench_dim
        w_f, b_valid, b_pad = self.tcn_in
        x = torch.where(
            force_mask.reshape(b * steps, 1),
            torch.addmm(b_valid, force.reshape(b * steps, wd), w_f),
            b_pad,
        )
        x = x.view(b, steps * ch)
        layers = self.tcn(steps)
        for big, bias, keep, mix_w, mix_b in layers[:-1]:
            v = _erf_gelu(torch.addmm(bias, _erf_gelu(x), big))
            n_rows = b * (v.shape[1] // ch)
            res = x if keep is None else x.index_select(1, keep)
            x = (
                torch.addmm(res.view(n_rows, ch), v.view(n_rows, ch), mix_w)
                .add_(mix_b)
                .view(v.shape)
            )
        big, bias, _, _, _ = layers[-1]
        v = _erf_gelu(torch.addmm(bias, _erf_gelu(x), big))  # (B, channels): the last step only
        w_res, w_mix, b_out = self.tcn_out
        g, beta, eps = self.tcn_ln
        return torch.layer_norm(
            torch.addmm(torch.addmm(b_out, x[:, -ch:], w_res), v, w_mix), (self.d,), g, beta, eps
        )

    def _inputs(
        self, state: torch.Tensor, reference: torch.Tensor, timing: torch.Tensor
    ) -> torch.Tensor:
        """[P_S(S_t), P_A(A_ref), u_xi] (B, 3d): one block-diagonal map, then the timing
        MLP's second layer."""
        b, d = state.shape[0], self.d
        wide, b_wide = self.inputs
        y = torch.addmm(b_wide, torch.cat([state, reference.reshape(b, -1), timing], dim=1), wide)
        w_t, b_t = self.timing
        u_timing = torch.addmm(b_t, _erf_gelu(y[:, 2 * d :]), w_t)
        return torch.cat([y[:, : 2 * d], u_timing], dim=1)

    def _heads(self, h: torch.Tensor) -> torch.Tensor:
        """(passes, B, d) normalized q_corr rows -> (passes, B, K * 9A)."""
        if not self.two_pass:
            return torch.addmm(self.head_b[0], h[0], self.head_w[0])[None]
        return torch.baddbmm(self.head_b, h, self.head_w)

    @torch.no_grad()
    def __call__(
        self,
        context: Prefix,
        force: torch.Tensor,
        force_mask: torch.Tensor,
        state: torch.Tensor,
        reference: torch.Tensor,
        timing: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """CorrectionStudent.forward's contract: -> (dF_hat, dD_hat), each (B, K, 9A)."""
        b = self._check(context, force, force_mask, state, reference, timing)
        d, heads, c = self.d, self.heads, self.n_ctx
        check_history(force, force_mask, self.wrench_dim)

        # Z_ctx: attention pooling of the projected prefix with constant queries
        tokens = context.tokens
        n = tokens.shape[1]
        w_in, b_in = self.ctx_in
        g, beta, eps = self.ctx_ln
        kv = torch.layer_norm(
            torch.addmm(b_in, tokens.reshape(b * n, -1), w_in), (d,), g, beta, eps
        ).view(b, n, d)
        scores = torch.where(
            context.mask[:, :, None], torch.matmul(kv, self.ctx_scores), self.minus_inf
        )
        pooled = torch.matmul(scores.softmax(1).transpose(1, 2), kv)  # (B, c * heads, d)
        z = torch.addmm(
            self.ctx_bias if b == 1 else self.ctx_bias.repeat(b, 1),
            pooled.view(b * c, heads * d),
            self.ctx_value,
        )
        g, beta, eps = self.ctx_norm
        w1, b1, w2, b2 = self.ctx_ff
        hidden = _erf_gelu(torch.addmm(b1, torch.layer_norm(z, (d,), g, beta, eps), w1))
        z_ctx = torch.addmm(z + b2, hidden, w2).view(b, c, d)

        # u_F, then P_S, P_A, P_xi
        u_force = self._force_token(force, force_mask)
        y = self._inputs(state, reference, timing)
        x = torch.cat(
            [z_ctx, u_force.view(b, 1, d), y.view(b, 3, d), self.query.expand(b, 1, d)], dim=1
        )  # (B, L, d)
        n_tok = x.shape[1]
        if self.two_pass:
            x = torch.where(self.blank_rows, self.force_blank, x).view(2 * b, n_tok, d)
            keys = self.keys if b == 1 else self.keys.repeat_interleave(b, dim=0)
        elif self.blind:
            x = torch.where(self.blank_rows[1], self.force_blank, x)
            keys = self.keys[1:]
        else:
            keys = None
        n_rows = x.shape[0]

        # Phi
        x = x.view(n_rows * n_tok, d)
        last = len(self.blocks) - 1
        for i, (g1, be1, eps1, w_qkv, b_qkv, w_o, b_o, g2, be2, eps2, w1, b1, w2, b2) in enumerate(
            self.blocks
        ):
            qkv = torch.addmm(b_qkv, torch.layer_norm(x, (d,), g1, be1, eps1), w_qkv)
            q, k, v = qkv.view(n_rows, n_tok, 3, heads, d // heads).permute(2, 0, 3, 1, 4)
            if i == last:  # only the q_corr row feeds the heads
                q, x = q[:, :, -1:], x.view(n_rows, n_tok, d)[:, -1]
            att = (
                F.scaled_dot_product_attention(q, k, v, attn_mask=keys)
                .transpose(1, 2)
                .reshape(x.shape[0], d)
            )
            x = torch.addmm(x, att, w_o).add_(b_o)
            hidden = _erf_gelu(torch.addmm(b1, torch.layer_norm(x, (d,), g2, be2, eps2), w1))
            x = torch.addmm(x, hidden, w2).add_(b2)
        g, beta, eps = self.norm
        out = self._heads(torch.layer_norm(x, (d,), g, beta, eps).view(n_rows // b, b, d))
        shape = (b, self.k_steps, self.pose_dim)
        if not self.two_pass:
            total = out[0].view(shape)
            return total, torch.zeros_like(total)
        return out[0].view(shape), out[1].view(shape)
