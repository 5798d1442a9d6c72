"""Training windows of one episode, picked by timestamp (never by an assumed rate).

For every image frame time t of an episode:
  state S_t            TCP pose + gripper at t (position/gripper interpolated
                       linearly, rotation by slerp)
  force history F_t    samples of the force signal on the grid s_i = t - (T-1-i)/f_c, i = 0..T-1,
                       T = round(T_F f_c) + 1, each the latest sample at or before s_i (causal
                       zero-order hold); grid points before the first sample are left padding (mask
                       False, value 0). The signal (model.force_signal) is the estimated TCP wrench
                       (6 per arm) or the external joint torques J(q)^T w derived from it (7 per
                       arm, fdl.data.joint_torques)
  action chunk         for j = 1..H the command in force at t_j = t + (j-1)/f_A (zero-order hold, as
                       commands are piecewise constant), relative to S_t (fdl.conventions.layout);
                       steps after the last command repeat it and are masked out
  future force         with `future=True`: the force signal at the chunk's step times t_j
                       (zero-order hold), the target of an auxiliary force prediction (TA-VLA's
                       torque head); masked like the chunk
  contact force        norm of the true contact force at t (for stratified analyses
                       only, never an input)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation, Slerp

from fdl.conventions.layout import FORCE_PER_ARM, pack, to_relative
from fdl.conventions.timing import TIME_EPS, history_grid, hold_index
from fdl.data.joint_torques import joint_torque_stream


@dataclass
class EpisodeWindows:
    """All windows of one episode, unnormalized. N frames, A arms, T history
    samples, H chunk steps."""

    time: np.ndarray  # (N,) frame times
    images: np.ndarray  # (N, C, 3, S, S) uint8
    state: np.ndarray  # (N, 10A) absolute state vectors
    state_pos: np.ndarray  # (N, A, 3)
    state_rot: np.ndarray  # (N, A, 3, 3)
    force: np.ndarray  # (N, T, DA) force-signal history (D = 6 wrench, 7 joint torques)
    force_mask: np.ndarray  # (N, T) bool
    actions: np.ndarray  # (N, H, 10A) relative chunks
    action_mask: np.ndarray  # (N, H) bool
    contact_force: np.ndarray  # (N,) true contact force norm (N) at t, max over arms
    # (N, H, DA) the force signal at the chunk's step times (future=True)
    future_force: np.ndarray | None = None


def interpolate_pose(stream_time, pos, rot, gripper, query):
    """Linear position/gripper and slerp rotation of (M, A, ...) streams at (N,) query times."""
    q = np.clip(query, stream_time[0], stream_time[-1])
    n_arms = pos.shape[1]
    out_pos = np.stack(
        [
            np.stack([np.interp(q, stream_time, pos[:, a, k]) for k in range(3)], -1)
            for a in range(n_arms)
        ],
        1,
    )
    out_grip = np.stack([np.interp(q, stream_time, gripper[:, a]) for a in range(n_arms)], 1)
    out_rot = np.stack(
        [Slerp(stream_time, Rotation.from_matrix(rot[:, a]))(q).as_matrix() for a in range(n_arms)],
        1,
    )
    return out_pos, out_rot, out_grip


def states_at(episode, times: np.ndarray):
    """State at (N,) times: pos (N, A, 3), rot (N, A, 3, 3), gripper (N, A) and the
    packed vector (N, 10A)."""
    pos, rot, grip = interpolate_pose(
        episode["proprio/time"],
        episode["proprio/tcp_pos"],
        episode["proprio/tcp_rot"],
        episode["proprio/gripper"],
        times,
    )
    state = pack(torch.from_numpy(pos), torch.from_numpy(rot), torch.from_numpy(grip)).numpy()
    return pos, rot, grip, state.astype(np.float32)


def force_stream(episode, signal: str = "wrench") -> tuple[np.ndarray, np.ndarray]:
    """An episode's force signal (model.force_signal) over the whole episode: times (Nc,),
    values (Nc, A, D)."""
    if signal == "wrench":
        return episode["wrench/time"], episode["wrench/estimated"]
    if signal == "joint_torque":
        return joint_torque_stream(episode)
    raise ValueError(f"model.force_signal={signal!r} is not one of {tuple(FORCE_PER_ARM)}")


def causal_histories(
    stream_time: np.ndarray, stream: np.ndarray, times: np.ndarray, history_s: float, rate_hz: float
) -> tuple[np.ndarray, np.ndarray]:
    """Causal histories of a (Nc, A, D) stream at (N,) times: values (N, T, AD) (0 where
    padded) and mask (N, T)."""
    grid = history_grid(times, history_s, rate_hz)
    idx, valid = hold_index(stream_time, grid)
    valid &= grid >= stream_time[0] - TIME_EPS
    return (stream[idx].reshape(*idx.shape, -1) * valid[..., None]).astype(np.float32), valid


def wrench_histories(episode, times: np.ndarray, history_s: float, rate_hz: float):
    """Causal estimated-wrench histories at (N,) times: values (N, T, 6A) (0 where
    padded) and mask (N, T)."""
    return causal_histories(*force_stream(episode), times, history_s, rate_hz)


def chunk_step_times(times: np.ndarray, horizon: int, image_hz: float) -> np.ndarray:
    """(N, H) times t + (j-1)/f_A of the chunk steps j = 1..H of queries at (N,) times."""
    return times[:, None] + np.arange(horizon)[None, :] / image_hz


def demonstrated_chunks(
    episode,
    times: np.ndarray,
    state_pos: np.ndarray,
    state_rot: np.ndarray,
    horizon: int,
    image_hz: float,
):
    """Commands in force at t + (j-1)/f_A, j = 1..horizon, relative to the given states: (N, H,
    10A), mask (N, H)."""
    action_time = episode["action/time"]
    steps = chunk_step_times(times, horizon, image_hz)
    idx, _ = hold_index(action_time, steps)
    actions = to_relative(
        torch.from_numpy(state_pos)[:, None],
        torch.from_numpy(state_rot)[:, None],
        torch.from_numpy(episode["action/pos"][idx]),
        torch.from_numpy(episode["action/rot"][idx]),
        torch.from_numpy(episode["action/gripper"][idx]),
    ).numpy()
    return actions.astype(np.float32), steps <= action_time[-1] + TIME_EPS


def contact_force_at(episode, times: np.ndarray) -> np.ndarray:
    """(N,) norm of the true contact force at each time (latest sample), max over arms."""
    idx, _ = hold_index(episode["wrench/time"], times)
    return (
        np.linalg.norm(episode["wrench/true"][idx][..., :3], axis=-1)
        .max(axis=-1)
        .astype(np.float32)
    )


def episode_windows(
    episode,
    cameras: tuple[str, ...],
    horizon: int,
    history_s: float,
    control_hz: float,
    image_hz: float,
    force_signal: str = "wrench",
    future: bool = False,
) -> EpisodeWindows:
    """Build every frame's window of one `sim.dataset.Episode` (`future`: with the
    future force signal)."""
    t = np.asarray(episode["images/time"], float)
    images = np.stack([episode[f"images/{c}"] for c in cameras], axis=1).transpose(0, 1, 4, 2, 3)
    pos, rot, _, state = states_at(episode, t)
    stream_time, stream = force_stream(episode, force_signal)
    force, force_mask = causal_histories(stream_time, stream, t, history_s, control_hz)
    actions, action_mask = demonstrated_chunks(episode, t, pos, rot, horizon, image_hz)
    future_force = None
    if future:
        idx, _ = hold_index(stream_time, chunk_step_times(t, horizon, image_hz))
        future_force = stream[idx].reshape(*idx.shape, -1).astype(np.float32)
    return EpisodeWindows(
        t,
        images,
        state,
        pos,
        rot,
        force,
        force_mask,
        actions,
        action_mask,
        contact_force_at(episode, t),
        future_force,
    )
