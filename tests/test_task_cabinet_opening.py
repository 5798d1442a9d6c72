"""cabinet_opening: the door opens only by contact, the hidden hinge changes the
model, force matters."""

import numpy as np
import pytest
from rollout import expert_wins, run_expert

import sim
from sim.tasks.base import EpisodeParams
from sim.tasks.cabinet_opening import DAMAGE_N, SUCCESS_ANGLE

TASK = "cabinet_opening"


def test_sighted_expert_opens_the_door(env):
    run_expert(env, seed=0, blind=False)
    assert env.success()
    assert env.task.door_angle(env.data) >= SUCCESS_ANGLE
    assert env.task.peak_force < DAMAGE_N


def test_blind_expert_slips_off_where_feel_follows_the_hinge(env):
    seed = 3
    run_expert(env, seed, blind=False)
    # the hinge sits over 2 cm closer to the handle than nominal
    assert env.params.hidden["radius"] < 0.22
    assert env.success()
    expert = run_expert(env, seed, blind=True)
    assert not env.success()
    # it pulled its whole nominal arc: the bar slipped off the fingertip
    assert expert.phase == "done"
    assert env.task.door_angle(env.data) < SUCCESS_ANGLE


def test_motion_that_never_touches_the_handle_fails(env):
    obs = env.reset(seed=0)
    start, rot = obs["tcp_pos"][0].copy(), obs["tcp_rot"][0].copy()
    for k in range(300):  # sweep 10 cm sideways above the door top and back
        offset = np.array([0.0, 0.1 * np.sin(np.pi * k / 300), 0.0])
        obs = env.step(sim.Command.single(start + offset, rot, 0.3))
        assert np.linalg.norm(env.true_contact_wrench()[0, :3]) == 0.0
    assert not env.success()
    assert abs(env.task.door_angle(env.data)) < 1e-3


def test_hidden_hinge_changes_the_model_but_not_what_is_seen(env):
    env.reset(seed=0)
    visible = dict(env.params.visible)
    models = []
    for hidden in (
        {"radius": 0.22, "frictionloss": 0.4, "damping": 0.3},
        {"radius": 0.26, "frictionloss": 1.2, "damping": 1.1},
    ):
        env.task.params = EpisodeParams(visible, hidden)
        env.task.apply(env.model, env.data, env.task.params)
        hinge = env.task._hinge, env.task._dof
        models.append(
            (
                env.model.jnt_pos[hinge[0]].copy(),
                env.model.dof_frictionloss[hinge[1]],
                env.model.dof_damping[hinge[1]],
                env.task.objects(env.model, env.data),
            )
        )
    (pos_a, fric_a, damp_a, seen_a), (pos_b, fric_b, damp_b, seen_b) = models
    assert np.isclose(pos_b[1] - pos_a[1], 0.04)
    assert fric_a != fric_b and damp_a != damp_b
    for name in seen_a:
        np.testing.assert_array_equal(seen_a[name], seen_b[name])


def test_seeds_draw_different_hidden_hinges(env):
    drawn = []
    for seed in (0, 1):
        env.reset(seed=seed)
        drawn.append(
            (env.model.jnt_pos[env.task._hinge].copy(), env.model.dof_frictionloss[env.task._dof])
        )
    assert not np.allclose(drawn[0][0], drawn[1][0])
    assert drawn[0][1] != drawn[1][1]


@pytest.mark.sim
def test_sighted_expert_succeeds_on_most_seeds(env):
    assert expert_wins(env, range(10)) >= 9
