"""Safety: per-task workspace floors, the contact-force reflex (safety stop) and
command validation."""

import numpy as np
import pytest

import sim
from fdl.bench.guard import plunge
from sim.controller import SafetyLimits
from sim.env import Command, EnvConfig
from sim.geometry import DOWN, rot_z
from sim.recorder import RecorderConfig, record_episode


@pytest.mark.parametrize("task", sim.TASKS)
def test_a_plunge_below_the_table_stops_at_the_task_floor(task):
    env = sim.make_env(task, cameras=False)
    floor = env.task.floor_z
    assert floor == pytest.approx(env.task.lowest_contact() - 0.03)
    peak, lowest = plunge(env)
    # not the box's -0.02 under the table
    assert lowest >= floor - 1e-12 and env.safety_report()[0]["workspace"] > 0
    # bimanual: the two arms touched (a safety stop too)
    collided = getattr(env.task, "arm_collision", False)
    assert env.safety_stopped() == (peak > env.config.limits.reflex_force or collided)
    if env.safety_stopped():  # the reflex ended the episode and holds the arm still
        assert env.failed()
        n = env.n_arms
        away = Command(np.tile([0.5, 0.0, 0.4], (n, 1)), np.stack([DOWN] * n), np.ones(n))
        assert np.linalg.norm(env.step(away)["qd"]) < 0.05
    else:
        for ctrl in env.controllers:
            assert ctrl.target[0][2] == pytest.approx(floor)


@pytest.mark.parametrize("task", sim.TASKS)
def test_by_default_a_plunge_hits_no_surface_hard(task):
    # the reflex lifted out of the way: what the default approach guard alone makes of a full-speed
    # plunge onto whatever lies below
    limits = SafetyLimits(reflex_force=np.inf)
    env = sim.make_env(task, cameras=False, config=EnvConfig(limits=limits))
    peak, _ = plunge(env, seconds=2.5)
    # without the guard: up to 420 N on button_pressing, usb_insertion, object_flipping, ...
    assert peak < 150.0


def test_the_approach_guard_caps_only_the_lead_towards_a_near_surface():
    def env(guard):
        env = sim.make_env(
            "button_pressing",
            cameras=False,
            config=EnvConfig(limits=SafetyLimits(approach_guard=guard)),
        )
        return env, env.reset(seed=0)

    (free, obs), (guarded, _) = env(False), env(True)
    aside = Command.single(obs["tcp_pos"][0] + [0.0, 0.05, 0.0], obs["tcp_rot"][0], 0.0)
    for e in (free, guarded):
        e.step(aside)  # sideways, far above the panel: nothing near
    assert guarded.controllers[0].report.approach == 0
    # down and aside
    plunge = Command.single(obs["tcp_pos"][0] + [0.0, 0.3, -0.5], obs["tcp_rot"][0], 0.0)
    for _ in range(200):
        for e in (free, guarded):
            e.step(plunge)
        if guarded.controllers[0].report.approach:
            break
    ctrl = guarded.controllers[0]
    assert ctrl.report.approach == 1  # the first tick it acted: both arms were identical until now
    (x0, y0, z0), (x1, y1, z1) = free.controllers[0].target[0], ctrl.target[0]
    assert (x1, y1) == pytest.approx(
        (x0, y0), abs=1e-9
    ) and z1 > z0  # only the lead towards the panel, cut
    assert ctrl.pos[2] - z1 <= ctrl._lead_per_speed * ctrl.limits.max_speed + 1e-9


def test_the_reflex_fires_above_its_threshold_holds_the_arm_and_ends_the_episode():
    def press(reflex_force):
        env = sim.make_env(
            "usb_insertion",
            cameras=False,
            config=EnvConfig(limits=SafetyLimits(reflex_force=reflex_force)),
        )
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
    assert max(forces[stop + 1 :]) < forces[stop] + 1.0  # stopped: no further pressing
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


@pytest.mark.parametrize(
    "rot",
    [5 * np.eye(3), np.zeros((3, 3)), np.diag([1.0, 1.0, -1.0]), DOWN * -1.0, np.eye(3) + 1e-3],
)
def test_a_command_rotation_must_be_a_rotation(rot):
    env = sim.make_env("usb_insertion", cameras=False)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"not a rotation matrix.*det R"):
        env.step(Command.single([0.5, 0.0, 0.2], rot, 0.0))


def test_float32_rotations_are_accepted():
    rot = (rot_z(0.3) @ DOWN).astype(np.float32).astype(np.float64)
    Command.single([0.5, 0.0, 0.2], rot, 0.0).validate(1)


def test_one_setting_guards_collection_and_evaluation_and_unguarded_data_and_runs_are_named_apart():
    from fdl import runs
    from fdl.config import compose
    from fdl.data.datamodule import dataset_dir
    from fdl.evaluate.rollouts import deployed_approach_guard

    default = compose(["smoke", "tasks/usb_insertion"])
    assert (
        default.data.approach_guard
        and default.deploy.approach_guard is None
        and deployed_approach_guard(default)
    )
    off = compose(["smoke", "tasks/usb_insertion"], ["data.approach_guard=false"])
    assert not deployed_approach_guard(off)  # evaluation follows the controller that made the data
    assert dataset_dir(off).name == dataset_dir(default).name + "-unguarded"
    for stage in ("stage1", "stage2", "stage3"):
        assert runs.run_name(off, stage) == runs.run_name(default, stage) + "-unguarded"
    assert deployed_approach_guard(
        compose(["smoke"], ["data.approach_guard=false", "deploy.approach_guard=true"])
    )
    assert not deployed_approach_guard(compose(["smoke"], ["deploy.approach_guard=false"]))


def test_deploy_approach_guard_reaches_the_evaluation_env():
    from fdl.evaluate.rollouts import TrialJob, trial_env

    for guard in (False, True):
        job = TrialJob(None, None, "usb_insertion", "default", 0, 0, 32, approach_guard=guard)
        env = trial_env(job)
        assert [c.limits.approach_guard for c in env.controllers] == [guard]
        env.close()
