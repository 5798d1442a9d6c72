"""The target equations (paper Eq. 7-10), on normalized action vectors (..., K, 10A).

    force target  dF_j = P(cond_j) - P(ref_j)
    delay target  dD_j = P(ref_j) - P(A_ref(t_j)) + Gamma_j
    alignment     Gamma_j = P(rel_{S_k}(abs_{S_t}(ref_j))) - P(ref_j)

so that P(A_ref(t_j)) + dF_j + dD_j = P(cond_j) + Gamma_j: executing the reference plus both
corrections in S_k-relative coordinates reproduces the force-conditioned teacher re-expressed at
S_k. P(.) selects the pose channels of a normalized vector.
"""

from __future__ import annotations

import torch

from fdl.conventions.layout import reexpress
from fdl.conventions.normalizer import Normalizer


def pose(vec: torch.Tensor, pose_index: torch.Tensor) -> torch.Tensor:
    """P(.): (..., 10A) normalized -> (..., 9A) pose channels."""
    return vec.index_select(-1, pose_index)


def realign(
    vec: torch.Tensor, normalizer: Normalizer, n_arms: int, from_pos, from_rot, to_pos, to_rot
) -> torch.Tensor:
    """Normalized relative actions (B, K, 10A) w.r.t. state `from` -> the same absolute
    poses relative to `to`.

    from_/to_pos (B, A, 3), from_/to_rot (B, A, 3, 3): absolute states (arm base frame).
    """
    raw = normalizer.unnormalize_actions(vec).double()
    moved = reexpress(
        raw,
        from_pos[:, None].double(),
        from_rot[:, None].double(),
        to_pos[:, None].double(),
        to_rot[:, None].double(),
        n_arms,
    )
    return normalizer.normalize_actions(moved.to(vec.dtype))


def alignment(
    ref: torch.Tensor,
    normalizer: Normalizer,
    n_arms: int,
    pose_index: torch.Tensor,
    state_t,
    state_k,
):
    """Gamma (B, K, 9A): re-expression of ref (rel. S_t) relative to S_k, minus ref, in
    normalized pose coords.

    state_t/state_k = (pos (B, A, 3), rot (B, A, 3, 3)).
    """
    moved = realign(ref, normalizer, n_arms, *state_t, *state_k)
    return pose(moved, pose_index) - pose(ref, pose_index)


def force_target(cond: torch.Tensor, ref: torch.Tensor, pose_index: torch.Tensor) -> torch.Tensor:
    """dF (B, K, 9A) = P(cond) - P(ref)."""
    return pose(cond, pose_index) - pose(ref, pose_index)


def delay_target(
    ref: torch.Tensor, ref_interp: torch.Tensor, gamma: torch.Tensor, pose_index: torch.Tensor
):
    """dD (B, K, 9A) = P(ref) - P(A_ref(t_j)) + Gamma."""
    return pose(ref, pose_index) - pose(ref_interp, pose_index) + gamma
