"""The URDF (pytorch-kinematics) and the MJCF (MuJoCo) describe the same Panda."""

import mujoco
import numpy as np
import pytorch_kinematics as pk
import torch

from sim import panda
from sim.scene import ArmMount, TaskFragment, build_mjcf


def _models():
    chain = pk.build_serial_chain_from_urdf(panda.panda_urdf().encode(), "tcp").to(
        dtype=torch.float64
    )
    model = mujoco.MjModel.from_xml_string(build_mjcf((ArmMount(),), TaskFragment()))
    return chain, model, mujoco.MjData(model)


def test_fk_and_jacobian_agree_with_mujoco_at_random_configurations():
    chain, model, data = _models()
    site = model.site("a0_tcp").id
    lo, hi = model.jnt_range[:7, 0], model.jnt_range[:7, 1]
    qs = np.random.default_rng(0).uniform(lo, hi, size=(25, 7))
    fk = chain.forward_kinematics(torch.from_numpy(qs)).get_matrix().numpy()
    jac = chain.jacobian(torch.from_numpy(qs)).numpy()
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    for i, q in enumerate(qs):
        data.qpos[:7] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_jacSite(model, data, jacp, jacr, site)
        np.testing.assert_allclose(fk[i, :3, 3], data.site_xpos[site], atol=1e-6)
        np.testing.assert_allclose(fk[i, :3, :3], data.site_xmat[site].reshape(3, 3), atol=1e-6)
        np.testing.assert_allclose(jac[i, :3], jacp[:, :7], atol=1e-6)
        np.testing.assert_allclose(jac[i, 3:], jacr[:, :7], atol=1e-6)


def test_urdf_and_mjcf_share_joint_limits():
    chain, model, _ = _models()
    lo, hi = chain.get_joint_limits()
    np.testing.assert_allclose(np.array(lo), model.jnt_range[:7, 0], atol=1e-9)
    np.testing.assert_allclose(np.array(hi), model.jnt_range[:7, 1], atol=1e-9)


def test_arm_geoms_never_collide_with_each_other():
    _, model, _ = _models()
    arm = [g for g in range(model.ngeom) if model.geom_contype[g] == panda.ARM_CONTYPE]
    assert len(arm) > 7
    for a in arm:
        for b in arm:
            assert not (model.geom_contype[a] & model.geom_conaffinity[b])
