"""6D rotations (column convention) and the relative/absolute pose layout, checked against scipy."""

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from fdl.conventions.layout import pose_indices, to_absolute, to_relative
from fdl.conventions.rotations import matrix_to_6d, six_d_to_matrix


def _random_rotations(n, seed=0):
    return torch.from_numpy(Rotation.random(n, random_state=seed).as_matrix())


def test_6d_is_the_first_two_columns():
    rot = _random_rotations(10)
    six = matrix_to_6d(rot)
    np.testing.assert_allclose(six[:, :3], rot[:, :, 0])
    np.testing.assert_allclose(six[:, 3:], rot[:, :, 1])


def test_gram_schmidt_round_trip_recovers_the_rotation():
    rot = _random_rotations(100)
    np.testing.assert_allclose(six_d_to_matrix(matrix_to_6d(rot)), rot, atol=1e-12)


def test_gram_schmidt_of_a_perturbed_6d_is_a_proper_rotation_close_to_scipy():
    rot = _random_rotations(50, seed=1)
    noisy = matrix_to_6d(rot) + 0.01 * torch.randn(
        50, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0)
    )
    out = six_d_to_matrix(noisy)
    eye = torch.eye(3, dtype=torch.float64).expand(50, 3, 3)
    np.testing.assert_allclose(out.transpose(1, 2) @ out, eye, atol=1e-12)
    np.testing.assert_allclose(torch.linalg.det(out), np.ones(50), atol=1e-12)
    angle = Rotation.from_matrix(out.numpy()).inv() * Rotation.from_matrix(rot.numpy())
    assert np.degrees(angle.magnitude()).max() < 2.0
    # The first column is kept in direction exactly (Gram-Schmidt starts from it).
    np.testing.assert_allclose(
        out[:, :, 0], noisy[:, :3] / noisy[:, :3].norm(dim=-1, keepdim=True), atol=1e-12
    )


def test_relative_and_absolute_poses_invert_each_other():
    n, arms = 8, 2
    s_pos, a_pos = (
        torch.randn(n, arms, 3, dtype=torch.float64),
        torch.randn(n, arms, 3, dtype=torch.float64),
    )
    s_rot = _random_rotations(n * arms, 2).reshape(n, arms, 3, 3)
    a_rot = _random_rotations(n * arms, 3).reshape(n, arms, 3, 3)
    grip = torch.rand(n, arms, dtype=torch.float64)
    vec = to_relative(s_pos, s_rot, a_pos, a_rot, grip)
    assert vec.shape == (n, 10 * arms)
    np.testing.assert_allclose(vec[:, :3], a_pos[:, 0] - s_pos[:, 0])
    expected_rel = Rotation.from_matrix(s_rot[:, 0].numpy()).inv() * Rotation.from_matrix(
        a_rot[:, 0].numpy()
    )
    np.testing.assert_allclose(six_d_to_matrix(vec[:, 3:9]), expected_rel.as_matrix(), atol=1e-12)
    pos, rot, g = to_absolute(s_pos, s_rot, vec, arms)
    np.testing.assert_allclose(pos, a_pos, atol=1e-12)
    np.testing.assert_allclose(rot, a_rot, atol=1e-12)
    np.testing.assert_allclose(g, grip)
    assert pose_indices(2) == list(range(9)) + list(range(10, 19))


def test_reexpress_matches_absolute_round_trip_and_is_identity_for_equal_states():
    from fdl.conventions.layout import reexpress

    n = 6
    s_pos, t_pos, a_pos = (torch.randn(n, 1, 3, dtype=torch.float64) for _ in range(3))
    s_rot, t_rot, a_rot = (_random_rotations(n, seed).reshape(n, 1, 3, 3) for seed in (4, 5, 6))
    vec = to_relative(s_pos, s_rot, a_pos, a_rot, torch.rand(n, 1, dtype=torch.float64))
    np.testing.assert_allclose(
        reexpress(vec, s_pos, s_rot, t_pos, t_rot, 1),
        to_relative(t_pos, t_rot, a_pos, a_rot, vec[:, 9:]),
        atol=1e-12,
    )
    noisy = vec + 0.1 * torch.randn_like(vec)  # not a valid 6D: still the identity, no Gram-Schmidt
    np.testing.assert_allclose(reexpress(noisy, s_pos, s_rot, s_pos, s_rot, 1), noisy, atol=1e-15)
