"""Batch-invariant inference: a row of a batch gets bit for bit what it gets alone (batch 1).

    out = per_row(fn, x, y)          # fn(x, y), each row alone and concatenated (fn(x, y) itself at batch 1)
    apply(fn, x, y)                  # fn(x, y): the same signature, for code that switches with `rowwise`
    addmm_rows(bias, x, w)           # torch.addmm(bias, x, w), each row of x a product of its own (no Python loop)

Batched evaluation (fdl.deploy.loop.run_episodes) runs many trials through one network call, and a trial's
outcome must not depend on which trials share its batch. torch promises no batch invariance on the CPU, so
the deployed networks take a `rowwise` flag (TemporalTeacher.sample, ActionExpert, PoseAdapter,
FusedStudent) that evaluates, one row at a time, exactly the computations whose result is known to depend
on the batch:
  - matrix products with ONE row per sample (M = B in BLAS terms): at batch 1 MKL takes its gemv path, whose
    sums are ordered differently from the gemm kernel that a batch of B >= 2 rows gets;
  - elementwise transcendental functions (SiLU, GELU, erf) on tensors whose size per sample is not a
    multiple of the vector width: torch evaluates the vector body and the scalar tail of a contiguous
    tensor with different implementations, and which elements fall in the tail depends on the batch.
`addmm_rows` evaluates the first case without a Python loop, as one batched matrix product of B one-row
products (measured: every row gets the bits of its batch-1 addmm). The fused student uses it for all its
one-row products: its elementwise functions (erf and addcmul) gave every row its batch-1 bits at every row
width measured (1 to 69 elements, 100, 176 and 200; 16 rows), where torch's GELU (at 1) and SiLU (at most
widths) did not; the teacher's networks keep `per_row`. Everything else keeps its batched call. What that
relies on was measured on this project's CPUs (MKL sgemm, oneDNN convolution, torch's CPU attention, one
thread): matrix products with M >= 2 give every row the same bits for any M and any placement of the row, and
row-wise kernels (LayerNorm, softmax, attention per batch and head, GroupNorm, convolution per sample) do not
depend on the other rows. tests/test_rowwise.py checks the deployed networks bit for bit at every batch width
and slot, and `fdl.deploy.policy.check_batch_invariance` repeats that check on the evaluating machine before a
batched evaluation starts, so a BLAS that behaves differently stops the evaluation instead of changing results.
Inference runs on one torch thread (a threaded kernel may split rows differently).
"""

from __future__ import annotations

from collections.abc import Callable

import torch


def apply(fn: Callable[..., torch.Tensor], *tensors: torch.Tensor) -> torch.Tensor:
    return fn(*tensors)


def per_row(fn: Callable[..., torch.Tensor], *tensors: torch.Tensor) -> torch.Tensor:
    """fn applied to each row (dim 0) of the tensors alone, the results concatenated along dim 0.

    At batch 1 this is fn(*tensors) itself, the call the unbatched path makes."""
    b = tensors[0].shape[0]
    if b == 1:
        return fn(*tensors)
    return torch.cat([fn(*(x[i:i + 1] for x in tensors)) for i in range(b)])


def addmm_rows(bias: torch.Tensor, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """torch.addmm(bias, x, weight) for x (B, k), weight (k, n), bias (n,) or (B, n), every row of x multiplied alone
    (B one-row products in one batched call) -> (B, n); torch.addmm itself at batch 1."""
    b = x.shape[0]
    if b == 1:
        return torch.addmm(bias, x, weight)
    return torch.baddbmm(bias.expand(b, weight.shape[1])[:, None], x[:, None], weight.expand(b, *weight.shape))[:, 0]


def rows(rowwise: bool) -> Callable[..., torch.Tensor]:
    """per_row when `rowwise`, else apply."""
    return per_row if rowwise else apply
