"""Training windows on hand-built timelines: timestamps, causal wrench history, chunk
steps, padding, masks."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from fdl.conventions.normalizer import Normalizer
from fdl.conventions.timing import history_grid
from fdl.data.windows import episode_windows

H, HISTORY_S, CONTROL_HZ, IMAGE_HZ = 12, 0.1, 100.0, 30.0


class FakeEpisode:
    """An Episode-like mapping: 1 s at 100 Hz, frames on the control ticks due at
    k/30 (like the env)."""

    def __init__(self, proprio_hz=100.0, duration=1.0):
        t = np.round(np.arange(0, duration + 1e-9, 0.01), 10)
        frames = (
            np.array(
                sorted({math.ceil(k * 100 / 30 - 1e-9) for k in range(int(duration * 30) + 1)})
            )
            / 100
        )
        tp = np.round(np.arange(0, duration + 1e-9, 1 / proprio_hz), 10)
        yaw = Rotation.from_euler("z", tp[:, None]).as_matrix()
        self.data = {
            "images/time": frames,
            "images/cam": np.broadcast_to(
                np.arange(len(frames), dtype=np.uint8)[:, None, None, None], (len(frames), 4, 4, 3)
            ),
            "proprio/time": tp,
            "proprio/tcp_pos": np.stack([tp, 0 * tp, 0 * tp + 0.2], -1)[:, None],
            "proprio/tcp_rot": yaw[:, None],
            "proprio/gripper": (tp > 0.5).astype(float)[:, None],
            "wrench/time": t,
            "wrench/estimated": np.repeat(np.arange(len(t), dtype=float)[:, None, None], 6, -1),
            "wrench/true": np.zeros((len(t), 1, 6)),
            "action/time": t,
            "action/pos": np.stack([t + 0.001, 0 * t, 0 * t + 0.2], -1)[:, None],
            "action/rot": Rotation.from_euler("z", t[:, None]).as_matrix()[:, None],
            "action/gripper": np.ones((len(t), 1)),
        }

    def __getitem__(self, key):
        return self.data[key]


def _windows(episode=None):
    return episode_windows(episode or FakeEpisode(), ("cam",), H, HISTORY_S, CONTROL_HZ, IMAGE_HZ)


def test_history_grid_is_causal_and_ends_at_t():
    grid = history_grid(np.array([0.5]), HISTORY_S, CONTROL_HZ)
    assert grid.shape == (1, 11)
    np.testing.assert_allclose(grid[0, -1], 0.5)
    np.testing.assert_allclose(np.diff(grid[0]), 0.01)


def test_one_window_per_frame_with_frame_timestamps_and_images():
    w = _windows()
    np.testing.assert_allclose(w.time[:4], [0.0, 0.04, 0.07, 0.10])
    assert w.images.shape == (len(w.time), 1, 3, 4, 4)
    np.testing.assert_array_equal(w.images[:, 0, 0, 0, 0], np.arange(len(w.time)))


def test_wrench_history_holds_the_latest_sample_and_left_pads_at_the_episode_start():
    w = _windows()
    frame = 1  # t = 0.04: grid -0.06 .. 0.04
    np.testing.assert_array_equal(w.force_mask[frame], [False] * 6 + [True] * 5)
    np.testing.assert_array_equal(w.force[frame, :6], 0.0)
    np.testing.assert_array_equal(w.force[frame, 6:, 0], [0, 1, 2, 3, 4])  # sample index = value
    later = 10  # t = 0.34: the whole grid is inside the episode
    assert w.force_mask[later].all()
    np.testing.assert_array_equal(w.force[later, :, 0], np.arange(24, 35))


def test_chunk_steps_are_the_commands_in_force_at_t_plus_j_over_30_relative_to_the_state():
    w = _windows()
    frame = 3  # t = 0.10
    t_j = 0.10 + np.arange(H) / IMAGE_HZ
    held = np.floor(t_j * 100 + 1e-6) / 100  # command issued at or before t_j
    # dp_x in base frame
    np.testing.assert_allclose(w.actions[frame, :, 0], held + 0.001 - 0.10, atol=1e-9)
    # R_rel = R_S^T R_A: a yaw difference of (held - t), expressed in 6D columns.
    yaw = np.arctan2(w.actions[frame, :, 4], w.actions[frame, :, 3])
    np.testing.assert_allclose(yaw, held - 0.10, atol=1e-9)
    assert w.action_mask[frame].all()


def test_chunks_past_the_episode_end_repeat_the_last_command_and_are_masked():
    w = _windows()
    last = len(w.time) - 1  # t = 1.0
    assert w.action_mask[last, 0] and not w.action_mask[last, 1:].any()
    np.testing.assert_allclose(w.actions[last, 1:], np.repeat(w.actions[last, :1], H - 1, 0))


def test_state_is_interpolated_when_proprioception_is_slower_than_the_frames():
    w = _windows(FakeEpisode(proprio_hz=20.0))
    np.testing.assert_allclose(w.state_pos[:, 0, 0], w.time, atol=1e-9)  # x = t, linear in time
    yaw = Rotation.from_matrix(w.state_rot[:, 0]).as_euler("xyz")[:, 2]
    np.testing.assert_allclose(yaw, w.time, atol=1e-9)  # slerp of a constant-rate yaw


def test_normalizer_round_trip_and_guards():
    gen = torch.Generator().manual_seed(0)
    states, actions, wrenches = (torch.randn(200, d, generator=gen) * 3 + 1 for d in (10, 10, 6))
    actions[:, 9] = 1.0  # a gripper channel that never moves
    norm = Normalizer(10, 10, 6)
    with pytest.raises(RuntimeError, match="not been fitted"):
        norm.normalize_actions(actions)
    norm.fit(states, actions, wrenches)
    z = norm.normalize_actions(actions)
    np.testing.assert_allclose(z[:, :9].mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(z[:, :9].std(0), 1, atol=1e-4)
    np.testing.assert_allclose(norm.unnormalize_actions(z), actions, atol=1e-5)
    assert torch.isfinite(z[:, 9]).all()
    bad = states.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        Normalizer(10, 10, 6).fit(bad, actions, wrenches)
    restored = Normalizer(10, 10, 6)
    restored.load_state_dict(norm.state_dict())
    np.testing.assert_allclose(restored.normalize_states(states), norm.normalize_states(states))
