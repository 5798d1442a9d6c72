"""Whiteboard wiping: force-regulated strokes wipe the strip; floating or digging in does not."""

import numpy as np
from rollout import run_expert

import sim
from sim.env import Command
from sim.experts.base import move_toward
from sim.geometry import DOWN
from sim.tasks.whiteboard_wiping import (
    BOARD_TOP,
    DAMAGE_N,
    ERASER_REACH,
    PATH_HALF,
    SUCCESS_FRACTION,
)

TASK = "whiteboard_wiping"


def _run_expert(seed: int, blind: bool):
    env = sim.make_env(TASK, cameras=False)
    run_expert(env, seed, blind)
    return env


def _stroke(env, obs, face_height: float):
    """Lower the eraser face to `face_height` over one end of the seen strip, then sweep it
    to the other end."""
    board = obs["objects"]["board"]
    target = obs["tcp_pos"][0].copy()
    z = face_height + ERASER_REACH
    ends = [np.array([board[0], board[1] + side * (PATH_HALF + 0.02), z]) for side in (-1, 1)]
    for goal in ends:
        arrived = False
        while not (arrived or env.failed()):
            target, arrived = move_toward(target, goal, 0.05)
            env.step(Command.single(target, DOWN, 0.0))


def test_sighted_expert_wipes_the_strip_within_the_force_band():
    env = _run_expert(seed=0, blind=False)
    assert env.success()
    assert env.task.wiped.mean() >= SUCCESS_FRACTION
    assert env.task.peak_force < DAMAGE_N


def test_blind_expert_presses_too_hard_on_a_raised_board():
    env = _run_expert(seed=0, blind=True)  # seed 0: the board sits 6 mm above the seen height
    assert env.params.hidden["height_offset"] > 0.005
    assert not env.success()


def test_wiping_in_the_air_wipes_nothing():
    env = sim.make_env(TASK, cameras=False)
    obs = env.reset(seed=0)
    _stroke(env, obs, BOARD_TOP + 0.03)
    assert not env.task.wiped.any()
    assert env.task.peak_force == 0.0
    assert not env.success()


def test_digging_into_the_board_damages_it():
    env = sim.make_env(TASK, cameras=False)
    obs = env.reset(seed=0)
    _stroke(env, obs, BOARD_TOP - 0.05)
    assert env.failed()
    assert env.task.peak_force >= DAMAGE_N
    assert not env.success()


def test_hidden_parameters_change_the_model_but_not_what_is_seen():
    env = sim.make_env(TASK, cameras=False)
    model, board = env.model, env.task._board
    seen, heights, quats = [], [], []
    for seed in (0, 1):
        obs = env.reset(seed=seed)
        seen.append(obs["objects"]["board"][2:].copy())
        heights.append(model.body_pos[board, 2])
        quats.append(model.body_quat[board].copy())
        assert np.isclose(heights[-1], BOARD_TOP + env.params.hidden["height_offset"])
        normal = env.data.xmat[board].reshape(3, 3)[:, 2]
        assert np.arccos(normal[2]) > 1e-3  # the surface really is tilted
    np.testing.assert_array_equal(seen[0], seen[1])
    assert heights[0] != heights[1]
    assert not np.allclose(quats[0], quats[1])
