"""Safety: per-task workspace floors, the contact-force reflex (safety stop) and command validation."""

import numpy as np
import pytest

import sim
from sim.controller import SafetyLimits
from sim.env import Command, EnvConfig
from sim.geometry import DOWN, rot_z
from sim.recorder import RecorderConfig, record_episode


def _plunge(env, seconds: float = 2.0):
    """Command the TCP 0.3 m below the table from the initial state; returns the peak true contact force and the
    lowest tracked (safety-limited) target height."""
    obs = env.reset(seed=0)
    pos, rot = obs["tcp_pos"].copy(), obs["tcp_rot"].copy()  # every arm plunges
    gripper = env.task.start_pose(env.params).gripper
    pos[:, 2] = -0.3
    peak, lowest = 0.0, np.inf
    for _ in range(int(seconds * sim.CONTROL_HZ)):
        env.step(Command(pos, rot, gripper))
        peak = max(peak, float(np.linalg.norm(env.true_contact_wrench()[:, :3], axis=1).max()))
        lowest = min(lowest, min(ctrl.target[0][2] for ctrl in env.controllers))
    return peak, lowest


@pytest.mark.parametrize("task", sim.TASKS)
def test_a_plunge_below_the_table_stops_at_the_task_floor(task):
    env = sim.make_env(task, cameras=False)
    floor = env.task.floor_z
    assert floor == pytest.approx(env.task.lowest_contact() - 0.03)
    peak, lowest = _plunge(env)
    assert lowest >= floor - 1e-12 and env.safety_report()[0]["workspace"] > 0  # not the box's -0.02 under the table
    collided = getattr(env.task, "arm_collision", False)  # bimanual: the two arms touched (a safety stop too)
    assert env.safety_stopped() == (peak > env.config.limits.reflex_force or collided)
    if env.safety_stopped():  # the reflex ended the episode and holds the arm still
        assert env.failed()
        n = env.n_arms
        away = Command(np.tile([0.5, 0.0, 0.4], (n, 1)), np.stack([DOWN] * n), np.ones(n))
        assert np.linalg.norm(env.step(away)["qd"]) < 0.05
    else:
        for ctrl in env.controllers:
            assert ctrl.target[0][2] == pytest.approx(floor)


def test_the_reflex_fires_above_its_threshold_holds_the_arm_and_ends_the_episode():
    def press(reflex_force):
        env = sim.make_env("usb_insertion", cameras=False, config=EnvConfig(limits=SafetyLimits(reflex_force=reflex_force)))
        env.reset(seed=0)
        for _ in range(100):
            env.step(Command.single([0.35, 0.25, 0.08], DOWN, 0.0))
        forces = []
        for _ in range(150):  # the plug on the table, the command at the task floor: about 12 N
            env.step(Command.single([0.35, 0.25, -0.3], DOWN, 0.0))
            forces.append(float(np.linalg.norm(env.true_contact_wrench()[0, :3])))
        return env, forces

    env, forces = press(100.0)
    assert 8.0 < forces[-1] < 20.0 and not env.safety_stopped()
    env, forces = press(8.0)
    assert env.safety_stopped() and env.failed()
    stop = next(i for i, f in enumerate(forces) if f > 8.0)
    assert max(forces[stop + 1:]) < forces[stop] + 1.0  # stopped: no further pressing
    held = env.controllers[0].target[0].copy()
    obs = env.step(Command.single([0.5, 0.0, 0.4], DOWN, 1.0))  # commands are ignored from now on
    np.testing.assert_allclose(env.controllers[0].target[0], held)
    assert obs["gripper"][0] < 0.05
    env.reset(seed=0)
    assert not env.safety_stopped() and not env.failed()


def test_a_safety_stop_ends_a_recorded_episode_and_is_recorded():
    config = RecorderConfig(env=EnvConfig(limits=SafetyLimits(reflex_force=3.0)))
    stopped = record_episode("button_pressing", seed=0, cameras=False, config=config, record=False)
    normal = record_episode("button_pressing", seed=0, cameras=False, record=False)
    assert stopped.safety_stop and not stopped.success and stopped.duration_s < normal.duration_s
    assert normal.success and not normal.safety_stop


@pytest.mark.parametrize("rot", [5 * np.eye(3), np.zeros((3, 3)), np.diag([1.0, 1.0, -1.0]), DOWN * -1.0,
                                 np.eye(3) + 1e-3])
def test_a_command_rotation_must_be_a_rotation(rot):
    env = sim.make_env("usb_insertion", cameras=False)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"not a rotation matrix.*det R"):
        env.step(Command.single([0.5, 0.0, 0.2], rot, 0.0))


def test_float32_rotations_are_accepted():
    rot = (rot_z(0.3) @ DOWN).astype(np.float32).astype(np.float64)
    Command.single([0.5, 0.0, 0.2], rot, 0.0).validate(1)
