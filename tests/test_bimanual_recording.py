"""A two-arm episode: recorded by sim.recorder, written and read back by sim.dataset, arm axis
A = 2 everywhere."""

import numpy as np
import pytest

from sim.dataset import ARM_STREAMS, Dataset, write_episode, write_info
from sim.recorder import RecorderConfig, dataset_info, record_episode
from sim.tasks.bimanual.base import ARMS

TASK = "plug_insertion"
CONFIG = RecorderConfig.with_image_size(32)
SEED = 0


@pytest.fixture(scope="module")
def record():
    return record_episode(TASK, seed=SEED, config=CONFIG)


def test_a_two_arm_episode_is_recorded_with_a_leading_arm_axis(record):
    ep = record.episode
    assert record.success and ep.n_arms == 2
    n = len(ep["proprio/time"])
    for group, streams in ARM_STREAMS.items():
        for key, shape in streams.items():
            assert ep[f"{group}/{key}"].shape == (n, 2, *shape), (group, key)
    assert ep.cameras == ("external", "a0_wrist", "a1_wrist")
    for camera in ep.cameras:
        assert ep[f"images/{camera}"].shape == (len(ep["images/time"]), 32, 32, 3)
    # Each arm's pose is in its own base frame: the bases sit 0.6 m apart along y, the hands 6+
    # cm apart in the world.
    world = ep["proprio/tcp_pos"] + np.array([m.pos for m in ARMS])[None]
    assert (world[:, 1, 1] - world[:, 0, 1]).min() > 0.06
    # Both arms felt contact: the inserter the plug on the rim, the holder the
    # push through the socket.
    assert (
        np.abs(ep["wrench/true"][:, 1, :3]).max() > 1.0
        and np.abs(ep["wrench/true"][:, 0, :3]).max() > 1.0
    )
    assert len(ep.safety) == 2 and not record.safety_stop


def test_two_arm_round_trip_through_a_dataset_directory(record, tmp_path):
    info = dataset_info(TASK, "default", 0, False, False, CONFIG)
    assert info.n_arms == 2 and info.cameras == ("external", "a0_wrist", "a1_wrist")
    write_info(tmp_path, info)
    write_episode(tmp_path, record.episode)
    dataset = Dataset(tmp_path, task=TASK)
    back = dataset.load(seed=SEED)
    assert back.n_arms == 2 and back.success and back.params == record.episode.params
    for group, arrays in record.episode.data.items():
        for key, value in arrays.items():
            np.testing.assert_array_equal(back.data[group][key], value)
    dataset.validate()
