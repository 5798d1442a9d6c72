"""Layout of the state and action vectors (docs/architecture.md sec. 3), per arm, arms concatenated.

Per arm: [p (3), R as 6D (6), gripper (1)] = 10 numbers, of which the first 9 are the pose.
States are absolute (arm base frame); action chunks are relative to the query state S:
dp = p_A - p_S, R_rel = R_S^T R_A, gripper absolute.
"""

from __future__ import annotations

import torch

from fdl.conventions.rotations import absolute_pose, matrix_to_6d, relative_pose, six_d_to_matrix

PER_ARM = 10
POSE_PER_ARM = 9
WRENCH_PER_ARM = 6
JOINTS_PER_ARM = 7
# model.force_signal -> channels per arm and time step of the force history: the TCP wrench [f; tau]
# or the external joint torques J(q)^T w (fdl.data.joint_torques)
FORCE_PER_ARM = {"wrench": WRENCH_PER_ARM, "joint_torque": JOINTS_PER_ARM}


def pose_indices(n_arms: int) -> list[int]:
    """Indices of the pose channels in a state/action vector of `n_arms` arms."""
    return [a * PER_ARM + i for a in range(n_arms) for i in range(POSE_PER_ARM)]


def gripper_indices(n_arms: int) -> list[int]:
    return [a * PER_ARM + POSE_PER_ARM for a in range(n_arms)]


def pack(pos: torch.Tensor, rot: torch.Tensor, gripper: torch.Tensor) -> torch.Tensor:
    """(..., A, 3), (..., A, 3, 3), (..., A) -> (..., A * 10)."""
    vec = torch.cat([pos, matrix_to_6d(rot), gripper.unsqueeze(-1)], dim=-1)
    return vec.flatten(-2)


def unpack(vec: torch.Tensor, n_arms: int):
    """(..., A * 10) -> pos (..., A, 3), rot (..., A, 3, 3) via Gram-Schmidt, gripper (..., A)."""
    per_arm = vec.unflatten(-1, (n_arms, PER_ARM))
    return per_arm[..., :3], six_d_to_matrix(per_arm[..., 3:9]), per_arm[..., 9]


def to_relative(state_pos, state_rot, pos, rot, gripper) -> torch.Tensor:
    """Absolute action poses (..., A, 3)/(..., A, 3, 3) -> relative action vectors (...,
    A*10) w.r.t. the state.

    state_pos/state_rot broadcast against pos/rot (e.g. (B, 1, A, 3) against a chunk (B, H, A, 3)).
    """
    dp, r_rel = relative_pose(state_pos, state_rot, pos, rot)
    return pack(dp, r_rel, gripper)


def to_absolute(state_pos, state_rot, vec: torch.Tensor, n_arms: int):
    """Relative action vectors (..., A*10) -> absolute pos (..., A, 3), rot (..., A, 3, 3),
    gripper (..., A)."""
    dp, r_rel, gripper = unpack(vec, n_arms)
    pos, rot = absolute_pose(state_pos, state_rot, dp, r_rel)
    return pos, rot, gripper


def reexpress(vec: torch.Tensor, from_pos, from_rot, to_pos, to_rot, n_arms: int) -> torch.Tensor:
    """Relative action vectors (..., 10A) w.r.t. state `from` -> relative to state `to`,
    same absolute poses.

    dp' = dp + p_from - p_to and R_rel' = R_to^T R_from R_rel, applied to the 6D columns linearly
    (no Gram-Schmidt), so it is exact for any 6D value and the identity when the states coincide.
    from_/to_pos (..., A, 3) and from_/to_rot (..., A, 3, 3) broadcast against vec's leading axes.
    """
    per_arm = vec.unflatten(-1, (n_arms, PER_ARM))
    dp = per_arm[..., :3] + from_pos - to_pos
    turn = to_rot.transpose(-1, -2) @ from_rot  # (..., A, 3, 3)
    cols = per_arm[..., 3:9].unflatten(-1, (2, 3))  # (..., A, 2, 3): the two columns
    cols = (turn[..., None, :, :] @ cols[..., None]).squeeze(-1)
    return torch.cat([dp, cols.flatten(-2), per_arm[..., 9:]], dim=-1).flatten(-2)
