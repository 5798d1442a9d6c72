"""plug_insertion: both arms, the hidden grip offset changes the port but not what is
seen, force matters."""

import numpy as np
import pytest
from rollout import expert_wins, run_expert

import sim
from sim.tasks.base import EpisodeParams
from sim.tasks.bimanual.plug_insertion import DAMAGE_N, SUCCESS_DEPTH

TASK = "plug_insertion"


def test_two_arms_each_with_its_own_controller_limits_and_wrench(env):
    obs = env.reset(seed=0)
    assert env.n_arms == 2 and obs["tcp_pos"].shape == (2, 3) and obs["wrench"].shape == (2, 6)
    assert env.camera_names == ("external", "a0_wrist", "a1_wrist")
    high0 = env.controllers[0].limits.workspace_high[1] + env.task.arms[0].pos[1]
    low1 = env.controllers[1].limits.workspace_low[1] + env.task.arms[1].pos[1]
    assert high0 < 0.0 < low1  # each hand on its own side of the table's centre line


def test_sighted_expert_inserts_and_blind_jams_on_the_rim(env):
    seed = 0
    run_expert(env, seed, blind=False)
    assert env.success() and not env.failed()
    assert env.task.tip_in_socket(env.data)[2] > SUCCESS_DEPTH and env.task.peak_force < DAMAGE_N
    # beyond clearance
    assert max(abs(env.params.hidden["offset_x"]), abs(env.params.hidden["offset_y"])) > 0.0004
    run_expert(env, seed, blind=True)
    assert not env.success() and env.timed_out() and not env.safety_stopped()


def test_hidden_grip_offset_moves_the_port_but_not_what_is_seen(env):
    env.reset(seed=0)
    visible = dict(env.params.visible)
    seen, ports = [], []
    for offset in (-0.002, 0.002):
        env.task.params = EpisodeParams(visible, {"offset_x": offset, "offset_y": -offset})
        env.task.apply(env.model, env.data, env.task.params)
        sim.env.mujoco.mj_forward(env.model, env.data)
        seen.append(env.task.objects(env.model, env.data)["socket"])
        ports.append(env.data.xpos[env.task._socket].copy())
    np.testing.assert_array_equal(seen[0], seen[1])
    np.testing.assert_allclose(ports[1] - ports[0], [0.004, -0.004, 0.0], atol=1e-9)


def test_a_forced_insertion_is_a_failure(env):
    run_expert(env, seed=1, blind=False)
    assert env.success()
    env.task.peak_force = DAMAGE_N + 1.0
    assert not env.success() and env.failed()


def test_the_arms_touching_is_a_safety_stop(env):
    obs = env.reset(seed=0)
    target, rot = obs["tcp_pos"].copy(), obs["tcp_rot"].copy()
    base_y = np.array([m.pos[1] for m in env.task.arms])
    target[:, 1] = -base_y  # both hands to the table's centre line (world y = 0) ...
    target[1, 2] = target[0, 2]  # ... at the same height: a1_'s fingers meet a0_'s socket bar
    for _ in range(300):
        env.step(sim.Command(target, rot, np.array([0.2, 0.0])))
        if env.failed():
            break
    # the corridor clamped both hands' commands
    assert min(c["workspace"] for c in env.safety_report()) > 0
    assert env.task.arm_collision and env.safety_stopped() and env.failed()
    held = [ctrl.target[0].copy() for ctrl in env.controllers]
    # both arms halted: commands are ignored
    env.step(sim.Command(obs["tcp_pos"], rot, np.array([0.2, 0.0])))
    for ctrl, pos in zip(env.controllers, held, strict=True):
        np.testing.assert_allclose(ctrl.target[0], pos)


@pytest.mark.sim
def test_sighted_expert_succeeds_on_most_seeds(env):
    assert expert_wins(env, range(10)) >= 9
