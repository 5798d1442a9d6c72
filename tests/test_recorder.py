"""The recorder runs the real env + expert and its episodes survive the dataset round trip."""

import itertools
import math

import numpy as np
import pytest

from sim.dataset import ARM_STREAMS, Dataset, measured_rate, write_episode, write_info
from sim.recorder import RecorderConfig, dataset_info, ordered_map, record_episode
from sim.wrench import ContactForceLowPass

CONFIG = RecorderConfig.with_image_size(32)
SEED = 4  # an episode the usb expert finishes in a few seconds


@pytest.fixture(scope="module")
def record():
    return record_episode("usb_insertion", seed=SEED, config=CONFIG)


def test_a_successful_episode_is_recorded_with_its_settled_end(record):
    ep = record.episode
    assert record.success and ep.success
    hold = CONFIG.hold_success_s
    assert record.completion_s + hold == pytest.approx(record.duration_s, abs=0.011)
    n = len(ep["proprio/time"])
    assert record.duration_s == pytest.approx(n / 100)  # one row per issued command
    assert ep["proprio/time"][0] == 0.0
    assert record.peak_true_force_n == pytest.approx(
        np.linalg.norm(ep["wrench/true"][:, 0, :3], axis=1).max()
    )
    lowpass = ContactForceLowPass(1)
    filtered = [
        lowpass.update(w)[0] for w in ep["wrench/estimated"]
    ]  # the recorded estimate, filtered
    assert record.peak_force_n >= max(filtered) > 0.0
    # the plug touched the socket (briefly: the filtered peak is lower)
    assert record.peak_true_force_n > 1.0
    assert "hidden.offset_x" in ep.params and set(ep.safety[0]) == {
        "workspace",
        "speed",
        "force",
        "approach",
    }


def test_recorded_streams_have_the_format_layout_and_rates(record):
    ep = record.episode
    n, a = len(ep["proprio/time"]), ep.n_arms
    for group, streams in ARM_STREAMS.items():
        np.testing.assert_array_equal(ep[f"{group}/time"], ep["proprio/time"])
        for key, shape in streams.items():
            assert (
                ep[f"{group}/{key}"].shape == (n, a, *shape)
                and ep[f"{group}/{key}"].dtype == np.float64
            )
    assert ep.cameras == ("external", "a0_wrist")
    frames = ep["images/external"]
    assert frames.dtype == np.uint8 and frames.shape == (len(ep["images/time"]), 32, 32, 3)
    assert measured_rate(ep["proprio/time"]) == pytest.approx(100.0, rel=1e-6)
    assert measured_rate(ep["images/time"]) == pytest.approx(30.0, rel=0.01)
    assert np.isin(
        ep["images/time"], ep["proprio/time"]
    ).all()  # frames are rendered on control ticks
    assert np.abs(frames[-1].astype(int) - frames[0]).mean() > 1.0  # the robot moved in view
    # Row 0 pairs the first observation with the first command, which starts at the observed TCP.
    assert np.linalg.norm(ep["action/pos"][0] - ep["proprio/tcp_pos"][0]) < 0.01


def test_round_trip_through_a_dataset_directory(record, tmp_path):
    write_info(tmp_path, dataset_info("usb_insertion", "default", 0, False, False, CONFIG))
    path = write_episode(tmp_path, record.episode)
    assert path.name == f"episode_{SEED:06d}.h5"
    dataset = Dataset(tmp_path, task="usb_insertion")
    assert dataset.seeds == [SEED]
    back = dataset.load(seed=SEED)
    assert (back.success, back.blind, back.seed, back.n_arms) == (True, False, SEED, 1)
    assert back.params == record.episode.params and back.safety == record.episode.safety
    for group, arrays in record.episode.data.items():
        assert set(back.data[group]) == set(arrays)
        for key, value in arrays.items():
            np.testing.assert_array_equal(back.data[group][key], value)
            assert back.data[group][key].dtype == value.dtype
    dataset.validate()


def test_time_limit_ends_an_unfinished_episode():
    short = record_episode(
        "usb_insertion", seed=SEED, config=RecorderConfig.with_image_size(16, time_limit_s=0.5)
    )
    assert not short.success and short.completion_s is None
    assert short.duration_s == pytest.approx(0.5)
    assert len(short.episode["proprio/time"]) == 50 and len(short.episode["images/time"]) == 15


def test_unrecorded_run_without_cameras_has_the_same_outcome(record):
    bare = record_episode("usb_insertion", seed=SEED, cameras=False, record=False)
    assert bare.episode is None
    assert (bare.success, bare.duration_s, bare.completion_s) == (
        record.success,
        record.duration_s,
        record.completion_s,
    )
    assert bare.peak_force_n == pytest.approx(record.peak_force_n)


def test_ordered_map_keeps_job_order_and_stops_an_endless_job_stream():
    results = ordered_map(math.factorial, itertools.count(), workers=2)
    assert list(itertools.islice(results, 8)) == [math.factorial(i) for i in range(8)]
    results.close()  # terminates the worker pool
    assert list(ordered_map(abs, [-3, 2, -1], workers=1)) == [3, 2, 1]
