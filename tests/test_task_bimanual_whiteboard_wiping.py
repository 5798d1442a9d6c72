"""bimanual_whiteboard_wiping: the held board's hidden height and tilt need feel; the
unseen board differs."""

import numpy as np
import pytest
from rollout import expert_wins, run_expert

import sim
from sim.tasks.base import EpisodeParams
from sim.tasks.bimanual.bimanual_whiteboard_wiping import DAMAGE_N, SUCCESS_FRACTION

TASK = "bimanual_whiteboard_wiping"


def test_sighted_expert_wipes_and_blind_misses_a_low_board(env):
    seed = 3
    run_expert(env, seed, blind=False)
    assert (
        env.success()
        and env.task.wiped.mean() >= SUCCESS_FRACTION
        and env.task.peak_force < DAMAGE_N
    )
    assert env.params.hidden["height_offset"] < -0.005  # the board sits low in the grip
    run_expert(env, seed, blind=True)
    assert not env.success() and env.timed_out() and env.task.wiped.mean() < SUCCESS_FRACTION


def test_hidden_grip_moves_the_board_but_not_what_is_seen(env):
    env.reset(seed=0)
    visible = dict(env.params.visible)
    seen, tops = [], []
    for hidden in (
        {"height_offset": -0.01, "tilt_x": -0.05, "tilt_y": 0.05},
        {"height_offset": 0.01, "tilt_x": 0.05, "tilt_y": -0.05},
    ):
        env.task.params = EpisodeParams(visible, hidden)
        env.task.apply(env.model, env.data, env.task.params)
        sim.env.mujoco.mj_forward(env.model, env.data)
        seen.append(env.task.objects(env.model, env.data))
        centre, rot = env.task.board_frame(env.data)
        tops.append((centre[2], rot[:, 2]))
    assert tops[1][0] - tops[0][0] == pytest.approx(0.02, abs=1e-6)
    # tilted the other way
    assert np.sign(tops[0][1][:2]).tolist() == (-np.sign(tops[1][1][:2])).tolist()
    for name in seen[0]:
        np.testing.assert_array_equal(seen[0][name], seen[1][name])


def test_unseen_variant_is_a_smaller_round_softer_board():
    boards = {}
    for variant in ("default", "unseen"):
        env = sim.make_env(TASK, variant=variant, cameras=False)
        obs = env.reset(seed=0)
        geom = env.model.geom("board").id
        boards[variant] = (
            int(env.model.geom_type[geom]),
            obs["objects"]["strip_end"][0] - obs["objects"]["board"][0],
            env.model.geom_solref[geom][0],
        )
    assert boards["default"][0] != boards["unseen"][0]
    assert boards["unseen"][1] < boards["default"][1]
    assert boards["unseen"][2] > boards["default"][2]  # a softer surface
    env = sim.make_env(TASK, variant="unseen", cameras=False)
    run_expert(env, seed=0, blind=False)
    assert env.success()


def test_a_wipe_that_damages_the_board_is_a_failure(env):
    run_expert(env, seed=0, blind=False)
    assert env.success()
    env.task.peak_force = DAMAGE_N + 1.0
    assert not env.success() and env.failed()


@pytest.mark.sim
def test_sighted_expert_succeeds_on_most_seeds(env):
    assert expert_wins(env, range(10)) >= 9
