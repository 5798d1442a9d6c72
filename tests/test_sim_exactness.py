"""The simulator's per-tick shortcuts compute what the plain numpy and MuJoCo expressions
compute, to the bit."""

import hashlib
import os
import subprocess
import sys

import mujoco
import numpy as np

import sim
from sim.geometry import max_force_norm
from sim.wrench import ContactForceLowPass, contact_rows


def _pushing_states(ticks: int = 500):
    """The object-flipping expert's env after every tick: fingertips on the object, the object
    on table and ledge."""
    env = sim.make_env("object_flipping", cameras=False)
    obs = env.reset(seed=0)
    expert = sim.make_expert("object_flipping", seed=0)
    expert.reset(obs)
    for _ in range(ticks):
        obs = env.step(expert.act(obs))
        yield env


def _truth_by_loop(model, data, truth):
    """The contact wrench as a loop over every contact (mj_contactForce, frame^T
    f, lever x force)."""
    tcp, total, buf = data.site_xpos[truth.arm.site], np.zeros(6), np.zeros(6)
    for i in range(data.ncon):
        contact = data.contact[i]
        on1, on2 = contact.geom1 in truth._hand_geoms, contact.geom2 in truth._hand_geoms
        if on1 == on2:
            continue
        mujoco.mj_contactForce(model, data, i, buf)
        force = contact.frame.reshape(3, 3).T @ buf[:3]
        force = -force if on1 else force
        total[:3] += force
        lever = contact.pos - tcp
        total[3:] += (
            lever[1] * force[2] - lever[2] * force[1],
            lever[2] * force[0] - lever[0] * force[2],
            lever[0] * force[1] - lever[1] * force[0],
        )
    r = truth.arm.base_rot
    return np.concatenate([r.T @ total[:3], r.T @ total[3:]])


def test_contact_torques_and_truth_match_the_plain_expressions():
    touched = 0
    for env in _pushing_states():
        m, d, est = env.model, env.data, env.estimators[0]
        rows = contact_rows(d)  # the contact rows, whatever their order
        plain = (
            d.efc_J.reshape(d.nefc, -1)[rows][:, est.arm.dof].T @ d.efc_force[rows]
            if d.nefc
            else np.zeros(7)
        )
        assert est.external_joint_torques(d).tobytes() == plain.tobytes()
        assert env.truths[0](m, d).tobytes() == _truth_by_loop(m, d, env.truths[0]).tobytes()
        touched += len({c.geom1 for c in d.contact} | {c.geom2 for c in d.contact}) > 3
    assert touched > 50


def test_one_arm_force_norm_and_low_pass_match_numpy():
    rng = np.random.default_rng(0)
    fast, plain = ContactForceLowPass(1), ContactForceLowPass(1)
    for _ in range(2000):
        wrench = rng.normal(size=(1, 6)) * 10.0 ** rng.uniform(-4, 3)
        assert max_force_norm(wrench) == float(np.linalg.norm(wrench[:, :3], axis=1).max())
        x, (b, a), z = wrench[:, :3], (plain.b, plain.a), plain._z
        y = b[0] * x + z[0]
        z[0], z[1] = b[1] * x - a[1] * y + z[1], b[2] * x - a[2] * y
        assert fast.update(wrench).tobytes() == np.linalg.norm(y, axis=-1).tobytes()


def test_camera_frames_are_mujoco_renderers_also_when_a_renderer_is_reused():
    frames = []
    for seed in (0, 1):  # the second env takes over the first one's renderer
        env = sim.make_env("button_pressing", seed=seed)
        obs = env.reset(seed=seed)
        renderer = mujoco.Renderer(env.model, env.config.cameras.height, env.config.cameras.width)
        for name in env.camera_names:
            renderer.update_scene(env.data, camera=name)
            assert np.array_equal(obs["images"][name], renderer.render())
        renderer.close()
        frames.append(obs["images"])
        env.close()
    # different episodes, different frames
    assert not np.array_equal(frames[0]["external"], frames[1]["external"])


FRAMES_DIGEST = """
import hashlib, sim
env = sim.make_env("plug_insertion", seed=3)
obs, digest = env.reset(seed=3), hashlib.sha256()
for name in sorted(obs["images"]):
    digest.update(obs["images"][name].tobytes())
print(digest.hexdigest())
"""


def test_the_software_rasterizer_draws_the_same_frames_in_one_thread_as_in_several():
    """sim sets LP_NUM_THREADS=0 (llvmpipe draws in the renderer's thread) for speed; the
    pixels stay llvmpipe's."""
    digests = set()
    for threads in ("0", "2"):
        env = {**os.environ, "LP_NUM_THREADS": threads, "MUJOCO_GL": "egl"}
        out = subprocess.run(
            [sys.executable, "-c", FRAMES_DIGEST],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
        digests.add(out.stdout.strip().splitlines()[-1])
    obs = sim.make_env("plug_insertion", seed=3).reset(seed=3)
    here = hashlib.sha256()
    for name in sorted(obs["images"]):
        here.update(obs["images"][name].tobytes())
    assert digests == {here.hexdigest()}
