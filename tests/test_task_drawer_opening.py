"""drawer_opening: the cabinet moves unless braced as hard as the drawer resists; the hidden
physics is unseen."""

import numpy as np
import pytest
from rollout import expert_wins, run_expert

import sim
from sim.tasks.base import EpisodeParams
from sim.tasks.bimanual.drawer_opening import DAMAGE_N, MAX_DISPLACEMENT, SUCCESS_OPEN

TASK = "drawer_opening"


def test_sighted_expert_opens_the_drawer_and_holds_the_cabinet(env):
    run_expert(env, seed=1, blind=False)
    assert env.success() and not env.failed()
    assert env.task.opening(env.data) >= SUCCESS_OPEN
    assert env.task.max_displacement < MAX_DISPLACEMENT / 2 and env.task.peak_force < DAMAGE_N


@pytest.mark.parametrize(("seed", "how"), [(1, "dragged"), (5, "shoved")])
def test_blind_brace_lets_the_cabinet_move(env, seed, how):
    run_expert(env, seed, blind=True)
    assert not env.success() and env.failed() and not env.safety_stopped()
    assert env.task.max_displacement > MAX_DISPLACEMENT
    cabinet_x = env.data.qpos[env.task._cab_qpos[0]]
    # toward the puller, or pushed away
    assert (cabinet_x < 0) if how == "dragged" else (cabinet_x > 0)
    if how == "shoved":
        assert env.task.opening(env.data) < 0.001  # before the pull began


def test_a_drawer_that_never_opens_fails(env):
    obs = env.reset(seed=0)
    for _ in range(200):  # hold the start pose: nothing touches the cabinet
        env.step(sim.Command(obs["tcp_pos"], obs["tcp_rot"], np.zeros(2)))
    assert not env.success() and not env.failed()
    assert env.task.opening(env.data) < 0.001 and env.task.displacement(env.data) < 1e-6


def test_hidden_physics_changes_the_model_but_not_what_is_seen(env):
    env.reset(seed=0)
    visible = dict(env.params.visible)
    models = []
    for hidden in (
        {"mass": 3.0, "mu": 0.05, "drawer_friction": 3.0, "catch": 2.0, "front_offset": -0.004},
        {"mass": 10.0, "mu": 0.1, "drawer_friction": 9.0, "catch": 10.0, "front_offset": 0.004},
    ):
        env.task.params = EpisodeParams(visible, hidden)
        env.task.apply(env.model, env.data, env.task.params)
        models.append(
            (
                env.model.body_pos[env.task._cabinet].copy(),
                env.model.body_mass[env.task._cabinet],
                env.model.dof_frictionloss[env.task._drawer_dof],
                env.task.objects(env.model, env.data),
            )
        )
    (pos_a, mass_a, fric_a, seen_a), (pos_b, mass_b, fric_b, seen_b) = models
    assert np.isclose(pos_b[0] - pos_a[0], 0.008) and mass_a != mass_b and fric_a != fric_b
    for name in seen_a:
        np.testing.assert_array_equal(seen_a[name], seen_b[name])


def test_damage_and_displacement_rules(env):
    run_expert(env, seed=0, blind=False)
    assert env.success()
    env.task.peak_force = DAMAGE_N + 1.0
    assert not env.success() and env.failed()
    env.task.peak_force = 0.0
    # the same state after the cabinet had slid away
    env.task.max_displacement = MAX_DISPLACEMENT + 0.001
    assert not env.success() and env.failed()


@pytest.mark.sim
def test_sighted_expert_succeeds_on_most_seeds(env):
    assert expert_wins(env, range(10)) >= 9
