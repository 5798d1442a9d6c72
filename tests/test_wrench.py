"""The torque-based wrench estimate tracks the simulator's contact-force truth."""

import numpy as np
import pytest

import sim
from sim.env import Command, EnvConfig
from sim.geometry import DOWN, rot_y
from sim.wrench import ContactForceLowPass, WrenchNoise


def _press(noise: WrenchNoise, rot=DOWN, depth=0.012):
    """Lower the held plug onto the table and press; returns estimated and true (T, 6)
    wrenches in contact."""
    env = sim.make_env("usb_insertion", cameras=False, config=EnvConfig(wrench_noise=noise))
    env.reset(seed=0)
    estimated, true = [], []
    for tick in range(400):
        z = max(0.09 - 0.05 * tick / sim.CONTROL_HZ, 0.03 - depth)  # plug tip 3 cm below the TCP
        obs = env.step(Command.single([0.35, 0.25, z], rot, 0.0))
        truth = env.true_contact_wrench()[0]
        if np.linalg.norm(truth[:3]) > 1.0:
            estimated.append(obs["wrench"][0])
            true.append(truth)
    return np.array(estimated), np.array(true)


def test_noise_free_estimate_matches_the_contact_truth():
    est, true = _press(WrenchNoise(force_std=0.0, torque_std=0.0))
    assert len(true) > 100
    force_rmse = np.sqrt(np.mean(np.sum((est[:, :3] - true[:, :3]) ** 2, axis=1)))
    torque_rmse = np.sqrt(np.mean(np.sum((est[:, 3:] - true[:, 3:]) ** 2, axis=1)))
    assert force_rmse < 0.05  # N
    assert torque_rmse < 0.01  # N*m
    # Pressing down on the table pushes the end effector up with about K * depth.
    assert 7.0 < np.median(true[-50:, 2]) < 12.0


def test_noisy_estimate_error_is_the_configured_noise():
    est, true = _press(WrenchNoise(force_std=0.2, torque_std=0.01), rot=rot_y(0.2) @ DOWN)
    err = est[:, :3] - true[:, :3]
    rmse = np.sqrt(np.mean(np.sum(err**2, axis=1)))
    assert rmse == pytest.approx(0.2 * np.sqrt(3), rel=0.25)
    assert np.abs(true[:, 3:]).max() > 0.1  # the tilted plug produces a moment about the TCP


def test_bias_is_constant_within_an_episode_and_redrawn_on_reset():
    env = sim.make_env(
        "usb_insertion",
        cameras=False,
        config=EnvConfig(wrench_noise=WrenchNoise(force_std=0.0, torque_std=0.0, force_bias=1.0)),
    )
    obs = env.reset(seed=1)
    first = obs["wrench"][0].copy()
    hold = Command.single(obs["tcp_pos"][0], DOWN, 0.0)
    # free space: bias only
    np.testing.assert_allclose(env.step(hold)["wrench"][0], first, atol=1e-6)
    assert np.abs(first[:3]).max() > 0.0
    second = env.reset(seed=2)["wrench"][0]
    assert not np.allclose(first, second)


def _filtered(samples: np.ndarray, arms: int = 1) -> np.ndarray:
    """(N, A, 6) wrench samples -> (N, A) filtered force norms, one update per sample."""
    lowpass = ContactForceLowPass(arms)
    return np.stack([lowpass.update(w) for w in samples])


def test_the_contact_force_low_pass_has_unit_dc_gain_per_arm():
    step = np.zeros((200, 2, 6))
    step[:, 0, :3] = [3.0, -4.0, 12.0]  # |f| = 13 N on arm 1
    step[:, 1, 3:] = 5.0  # arm 2: torques only, not a contact force
    out = _filtered(step, 2)
    np.testing.assert_allclose(out[-1], [13.0, 0.0], atol=1e-9)
    assert out[0, 0] < 13.0  # starts at rest


def test_the_low_pass_attenuates_a_one_tick_spike_and_is_causal():
    spike = np.zeros((100, 1, 6))
    spike[50, 0, 2] = 100.0  # a 10 ms solver transient
    out = _filtered(spike)[:, 0]
    assert (out[:50] == 0.0).all()  # nothing before the spike
    assert out.max() < 30.0  # about 28 % of the spike survives
    later = spike.copy()
    later[80, 0, 2] = 50.0  # a change in the future leaves the past unchanged
    np.testing.assert_array_equal(_filtered(later)[:80, 0], out[:80])
    with pytest.raises(ValueError, match="Nyquist"):
        ContactForceLowPass(1, rate_hz=100.0, cutoff_hz=60.0)
