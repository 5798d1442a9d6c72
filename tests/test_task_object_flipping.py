"""object_flipping: the object tips only when pushed, hidden contents change the
model, force matters."""

import numpy as np
import pytest
from rollout import expert_wins, run_expert

import sim
from sim.tasks.base import EpisodeParams
from sim.tasks.object_flipping import DAMAGE_N, SHAPES

TASK = "object_flipping"


@pytest.fixture(scope="module", params=["default", "unseen"])
def env(request):
    env = sim.make_env(TASK, variant=request.param, cameras=False)
    yield env
    env.close()


def test_sighted_expert_tips_the_object_onto_its_side(env):
    run_expert(env, seed=0, blind=False)
    assert env.success()
    assert abs(env.task.tilt(env.data) - np.pi / 2) < np.deg2rad(15)
    assert env.task.peak_force < DAMAGE_N


def test_blind_push_leaves_a_back_heavy_object_standing(env):
    seed = 6  # contents low (and, for the box, toward the back): it tips late
    run_expert(env, seed, blind=False)
    assert env.success()
    assert env.params.hidden["com_z"] < -0.1
    run_expert(env, seed, blind=True)
    assert not env.success()
    # pushed short of its tipping point, it fell back
    assert env.task.tilt(env.data) < np.deg2rad(5)


def test_motion_that_never_touches_the_object_fails(env):
    obs = env.reset(seed=0)
    start, rot = obs["tcp_pos"][0].copy(), obs["tcp_rot"][0].copy()
    for k in range(300):  # descend behind the object and back up, never reaching it
        offset = np.array([0.0, 0.0, -0.1 * np.sin(np.pi * k / 300)])
        obs = env.step(sim.Command.single(start + offset, rot, 0.0))
        assert np.linalg.norm(env.true_contact_wrench()[0, :3]) == 0.0
    assert not env.success()
    assert env.task.tilt(env.data) < 1e-3


def test_hidden_contents_change_the_model_but_not_what_is_seen(env):
    env.reset(seed=0)
    visible, task, body = dict(env.params.visible), env.task, env.task._body
    shape = task.shape
    light = {
        "mass": 0.4,
        "friction": 0.5,
        "com_x": shape.com_x[0],
        "com_z": shape.com_z[0],
        "d_depth": -0.002,
        "d_width": 0.0,
        "d_height": -0.002,
    }
    heavy = {
        "mass": 1.2,
        "friction": 0.9,
        "com_x": shape.com_x[1],
        "com_z": shape.com_z[1],
        "d_depth": 0.002,
        "d_width": 0.002,
        "d_height": 0.002,
    }
    seen, fields = [], []
    for hidden in (light, heavy):
        task.params = EpisodeParams(visible, hidden)
        task.apply(env.model, env.data, task.params)
        fields.append(
            (
                env.model.body_mass[body],
                env.model.body_ipos[body].copy(),
                env.model.geom_size[task._geom].copy(),
                env.model.geom_friction[task._geom, 0],
            )
        )
        seen.append(task.objects(env.model, env.data))
    (mass_a, com_a, size_a, fric_a), (mass_b, com_b, size_b, fric_b) = fields
    assert np.isclose(mass_b, 3 * mass_a) and fric_a != fric_b
    assert com_b[2] > com_a[2]
    assert np.all(size_b[:2] > size_a[:2])
    for name in seen[0]:
        np.testing.assert_array_equal(seen[0][name], seen[1][name])


def test_seeds_draw_different_hidden_objects(env):
    drawn = []
    for seed in (0, 1):
        env.reset(seed=seed)
        m, task = env.model, env.task
        drawn.append(
            (
                m.body_mass[task._body],
                m.body_ipos[task._body].copy(),
                m.geom_size[task._geom].copy(),
            )
        )
    assert drawn[0][0] != drawn[1][0]
    assert not np.allclose(drawn[0][1], drawn[1][1])
    assert not np.allclose(drawn[0][2], drawn[1][2])


def test_unseen_variant_is_another_shape():
    import mujoco

    geoms = {}
    for variant in ("default", "unseen"):
        env = sim.make_env(TASK, variant=variant, cameras=False)
        obs = env.reset(seed=0)
        geom = env.task._geom
        geoms[variant] = (
            int(env.model.geom_type[geom]),
            env.model.geom_size[geom].copy(),
            obs["objects"]["object"],
        )
        env.close()
    assert geoms["default"][0] == mujoco.mjtGeom.mjGEOM_BOX
    assert geoms["unseen"][0] == mujoco.mjtGeom.mjGEOM_CYLINDER
    assert SHAPES["unseen"].height > SHAPES["default"].height
    assert geoms["unseen"][2][2] > geoms["default"][2][2]  # the seen object is taller


@pytest.mark.sim
def test_sighted_expert_succeeds_on_most_seeds(env):
    assert expert_wins(env, range(10)) >= 9
