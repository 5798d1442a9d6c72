"""Target magnitudes in physical units: the translation and rotation each target applies
to its reference."""

import math

import torch

from fdl.analysis.target_magnitudes import magnitudes
from fdl.conventions.rotations import matrix_to_6d
from fdl.deploy.executor import CorrectionClip


def test_magnitudes_are_millimetres_and_degrees_of_each_part_and_their_sum():
    std = torch.full((9,), 0.01, dtype=torch.float64)
    mean = torch.cat([torch.zeros(3), matrix_to_6d(torch.eye(3, dtype=torch.float64)[None])[0]])
    clip = CorrectionClip(mean, std, n_arms=1)
    reference = torch.zeros(1, 1, 9, dtype=torch.float64)  # the mean pose: identity rotation
    force = torch.zeros(1, 1, 9, dtype=torch.float64)
    force[..., 0] = 0.2  # 0.2 std = 2 mm along x
    delay = torch.zeros(1, 1, 9, dtype=torch.float64)
    angle = math.radians(1.0)  # a 1 deg turn about z, as a change of the 6D columns
    turned = matrix_to_6d(
        torch.tensor(
            [
                [
                    [math.cos(angle), -math.sin(angle), 0.0],
                    [math.sin(angle), math.cos(angle), 0.0],
                    [0.0, 0.0, 1.0],
                ]
            ],
            dtype=torch.float64,
        )
    )[0]
    delay[..., 3:] = (turned - mean[3:]) / std[3:]
    delay[..., 1] = -0.2  # and 2 mm along -y
    mags = magnitudes(
        [{"reference": reference, "force_target": force, "delay_target": delay}], clip
    )
    assert abs(mags["force"][0][0] - 2.0) < 1e-9 and abs(mags["force"][1][0]) < 1e-9
    assert abs(mags["delay"][0][0] - 2.0) < 1e-9 and abs(mags["delay"][1][0] - 1.0) < 1e-6
    assert (
        abs(mags["total"][0][0] - 2.0 * math.sqrt(2.0)) < 1e-9
        and abs(mags["total"][1][0] - 1.0) < 1e-6
    )
