"""The 6D rotation representation (Zhou et al.): the first two COLUMNS of R,
decoded by Gram-Schmidt.

Column convention everywhere in fdl (pytorch3d uses rows; never mix the two). Works on any
leading batch shape, for torch tensors.
"""

from __future__ import annotations

import math

import torch


def matrix_to_6d(rot: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6) = [first column; second column]."""
    return torch.cat([rot[..., :, 0], rot[..., :, 1]], dim=-1)


def six_d_to_matrix(six: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt: b1 = a1/|a1|, b2 = unit(a2 - (b1.a2)
    b1), b3 = b1 x b2."""
    a1, a2 = six[..., :3], six[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(eps)
    a2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2 / a2.norm(dim=-1, keepdim=True).clamp_min(eps)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def relative_pose(p_ref: torch.Tensor, r_ref: torch.Tensor, p: torch.Tensor, r: torch.Tensor):
    """Pose (p, R) relative to a reference: (p - p_ref, R_ref^T R). Shapes
    (..., 3) and (..., 3, 3)."""
    return p - p_ref, r_ref.transpose(-1, -2) @ r


def absolute_pose(p_ref: torch.Tensor, r_ref: torch.Tensor, dp: torch.Tensor, r_rel: torch.Tensor):
    """Inverse of `relative_pose`: (p_ref + dp, R_ref R_rel)."""
    return p_ref + dp, r_ref @ r_rel


def rotation_angle(r_a: torch.Tensor, r_b: torch.Tensor) -> torch.Tensor:
    """Geodesic angle (rad) between rotation matrices (..., 3, 3), via atan2(sin, cos) of R = Ra^T
    Rb (exact near 0)."""
    r = r_a.transpose(-1, -2) @ r_b
    sin = (r - r.transpose(-1, -2)).flatten(-2).norm(dim=-1) / (2.0 * math.sqrt(2.0))
    cos = (r.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    return torch.atan2(sin, cos)
