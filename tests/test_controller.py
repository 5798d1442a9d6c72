"""Cartesian impedance control: free-space tracking, IK start poses, and the
enforced safety limits."""

import numpy as np
import pytest

import sim
from sim.controller import SafetyLimits
from sim.env import Command, EnvConfig
from sim.geometry import DOWN, rot_x


@pytest.fixture(scope="module")
def env():
    env = sim.make_env("usb_insertion", cameras=False)
    env.reset(seed=0)
    return env


def _hold(env, pos, rot, seconds):
    obs = None
    for _ in range(int(seconds * sim.CONTROL_HZ)):
        obs = env.step(Command.single(pos, rot, 1.0))
    return obs


def test_reset_places_the_tcp_at_the_task_start_pose(env):
    obs = env.reset(seed=3)
    start = env.task.start_pose(env.params)
    np.testing.assert_allclose(obs["tcp_pos"][0], start.pos[0], atol=2e-3)
    np.testing.assert_allclose(obs["tcp_rot"][0], start.rot[0], atol=1e-2)


def test_free_space_step_response_settles_to_sub_millimetre(env):
    obs = env.reset(seed=0)
    goal = obs["tcp_pos"][0] + np.array([0.04, -0.03, 0.05])
    goal_rot = rot_x(0.15) @ DOWN
    obs = _hold(env, goal, goal_rot, 2.0)
    assert np.linalg.norm(obs["tcp_pos"][0] - goal) < 1e-3
    angle = np.arccos(np.clip((np.trace(goal_rot.T @ obs["tcp_rot"][0]) - 1) / 2, -1, 1))
    assert np.degrees(angle) < 0.5


def test_moving_target_is_tracked_with_small_lag(env):
    obs = env.reset(seed=0)
    start = obs["tcp_pos"][0].copy()
    errors = []
    for tick in range(150):  # 5 cm/s along y for 1.5 s
        target = start + np.array([0.0, 0.05 * tick / sim.CONTROL_HZ, 0.0])
        obs = env.step(Command.single(target, DOWN, 1.0))
        errors.append(np.linalg.norm(obs["tcp_pos"][0] - target))
    assert max(errors[50:]) < 5e-3


def test_workspace_limit_is_enforced_and_reported(env):
    env.reset(seed=0)
    obs = _hold(env, np.array([0.5, 0.0, 1.5]), DOWN, 2.0)
    assert obs["tcp_pos"][0, 2] < env.config.limits.workspace_high[2] + 2e-3
    assert env.safety_report()[0]["workspace"] > 0


def test_speed_limit_is_enforced_and_reported(env):
    obs = env.reset(seed=0)
    far = obs["tcp_pos"][0] + np.array([0.0, 0.25, 0.0])
    positions = [obs["tcp_pos"][0]]
    for _ in range(60):
        positions.append(env.step(Command.single(far, DOWN, 1.0))["tcp_pos"][0])
    speeds = np.linalg.norm(np.diff(positions, axis=0), axis=1) * sim.CONTROL_HZ
    assert speeds.max() < env.config.limits.max_speed * 1.15
    assert env.safety_report()[0]["speed"] > 0


def test_commanded_force_limit_caps_the_contact_force():
    limits = SafetyLimits(max_force=8.0)
    env = sim.make_env("usb_insertion", cameras=False, config=EnvConfig(limits=limits))
    env.reset(seed=0)
    _hold(env, np.array([0.35, 0.25, 0.08]), DOWN, 1.0)
    # held at the task floor, 1.5 cm deep: 12 N unclipped
    obs = _hold(env, np.array([0.35, 0.25, -0.02]), DOWN, 1.5)
    true_force = env.true_contact_wrench()[0, :3]
    assert env.safety_report()[0]["force"] > 0
    assert np.linalg.norm(true_force) < limits.max_force * 1.1
    assert obs["wrench"][0, 2] > 0.8 * limits.max_force


@pytest.mark.parametrize(
    "command, message",
    [
        (Command(np.zeros((2, 3)), np.stack([DOWN, DOWN]), np.zeros(2)), "shape"),
        (Command.single([np.nan, 0, 0.2], DOWN, 0.0), "NaN"),
    ],
)
def test_bad_commands_are_rejected_with_a_clear_error(env, command, message):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(command)
