"""Button pressing: the sighted expert clicks and releases the button, misses or
breaks it otherwise."""

import numpy as np
from rollout import run_expert

import sim
from sim.env import Command
from sim.experts.base import move_toward
from sim.geometry import DOWN
from sim.tasks.button_pressing import CAP_TOP, DAMAGE_N

TASK = "button_pressing"


def _run_expert(seed: int, blind: bool):
    env = sim.make_env(TASK, cameras=False)
    run_expert(env, seed, blind)
    return env


def _run_to(env, obs, height: float, seconds: float, speed: float = 0.05):
    """Move the TCP above the seen button to `height` (z) and hold it there until
    `seconds` have passed."""
    button = obs["objects"]["button"]
    target = obs["tcp_pos"][0].copy()
    goal = np.array([button[0], button[1], height])
    while env.time < seconds and not env.failed():
        target, _ = move_toward(target, goal, speed)
        obs = env.step(Command.single(target, DOWN, 0.0))
    return obs


def test_sighted_expert_clicks_then_releases_without_damage():
    env = _run_expert(seed=0, blind=False)
    assert env.success()
    assert env.task.clicked
    assert env.task.peak_force < DAMAGE_N
    assert env.time < env.task.time_limit


def test_blind_expert_under_presses_a_stiff_button():
    # seed 0: a stiff spring the nominal press does not overcome
    env = _run_expert(seed=0, blind=True)
    assert env.params.hidden["stiffness"] > 1500.0
    assert not env.success()
    assert not env.task.clicked


def test_hovering_above_the_button_never_clicks_it():
    env = sim.make_env(TASK, cameras=False)
    obs = env.reset(seed=0)
    _run_to(env, obs, CAP_TOP + 0.03, seconds=2.0)
    assert not env.task.clicked
    assert env.task.peak_force == 0.0
    assert not env.success()


def test_ramming_the_button_breaks_it():
    env = sim.make_env(TASK, cameras=False)
    obs = env.reset(seed=0)
    # 5 cm past the cap top: the stop takes the arm's full push
    _run_to(env, obs, CAP_TOP - 0.05, seconds=4.0)
    assert env.task.clicked
    assert env.failed()
    assert env.task.peak_force >= DAMAGE_N
    assert not env.success()


def test_hidden_parameters_change_the_model_but_not_what_is_seen():
    env = sim.make_env(TASK, cameras=False)
    model, joint, panel = env.model, env.task._joint, env.task._panel
    seen, physics = [], []
    for seed in (0, 1):
        obs = env.reset(seed=seed)
        seen.append(obs["objects"]["button"][2])
        physics.append(
            (model.jnt_stiffness[joint], model.jnt_range[joint, 0], model.body_pos[panel, 2])
        )
        hidden = env.params.hidden
        assert model.jnt_stiffness[joint] == hidden["stiffness"]
        assert model.body_pos[panel, 2] == hidden["panel_offset"]
    assert seen[0] == seen[1] == CAP_TOP
    assert all(a != b for a, b in zip(*physics, strict=True))
