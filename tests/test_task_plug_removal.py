"""plug_removal: the strip lifts with the plug unless held down as hard as the plug resists;
hidden physics unseen."""

import numpy as np
import pytest
from rollout import expert_wins, run_expert

import sim
from sim.tasks.base import EpisodeParams
from sim.tasks.bimanual.plug_removal import DAMAGE_N, LIFTED, MAX_DISPLACEMENT, PINS_OUT

TASK = "plug_removal"


def test_sighted_expert_pulls_the_plug_and_blind_lifts_the_strip(env):
    seed = 0
    run_expert(env, seed, blind=False)
    assert env.success() and env.task.rise(env.data) >= LIFTED > PINS_OUT
    assert env.task.max_displacement < MAX_DISPLACEMENT / 5 and env.task.peak_force < DAMAGE_N
    hidden = env.params.hidden
    # holds tighter than the weight and a nominal press
    assert hidden["retention"] > hidden["mass"] * 9.81 + 10.0
    run_expert(env, seed, blind=True)
    assert not env.success() and env.failed() and not env.safety_stopped()
    # came up with it
    assert env.task.max_displacement > MAX_DISPLACEMENT and env.task.rise(env.data) < PINS_OUT


def test_hidden_physics_changes_the_model_but_not_what_is_seen(env):
    env.reset(seed=0)
    visible = dict(env.params.visible)
    models = []
    for hidden in (
        {"retention": 8.0, "mass": 0.3, "mu": 0.2},
        {"retention": 20.0, "mass": 0.6, "mu": 0.5},
    ):
        env.task.params = EpisodeParams(visible, hidden)
        env.task.apply(env.model, env.data, env.task.params)
        models.append(
            (
                env.model.body_mass[env.task._strip],
                env.model.geom_friction[env.task._strip_geom, 0],
                env.data.qfrc_applied[env.task._plug_dof],
                env.task.objects(env.model, env.data),
            )
        )
    (mass_a, mu_a, hold_a, seen_a), (mass_b, mu_b, hold_b, seen_b) = models
    assert mass_a != mass_b and mu_a != mu_b and hold_a == -8.0 and hold_b == -20.0
    for name in seen_a:
        np.testing.assert_array_equal(seen_a[name], seen_b[name])


def test_an_untouched_plug_stays_seated(env):
    obs = env.reset(seed=0)
    for _ in range(200):
        env.step(sim.Command(obs["tcp_pos"], obs["tcp_rot"], np.array([0.0, 0.6])))
    assert not env.success() and not env.failed()
    assert abs(env.task.rise(env.data)) < 1e-3 and env.task.displacement(env.data) < 1e-3


def test_damage_and_displacement_rules(env):
    run_expert(env, seed=1, blind=False)
    assert env.success()
    env.task.peak_force = DAMAGE_N + 1.0
    assert not env.success() and env.failed()
    env.task.peak_force = 0.0
    env.task.max_displacement = MAX_DISPLACEMENT + 0.001
    assert not env.success() and env.failed()


@pytest.mark.sim
def test_sighted_expert_succeeds_on_most_seeds(env):
    assert expert_wins(env, range(10)) >= 9
