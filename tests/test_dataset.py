"""The dataset format: atomic episode files, and a clear error for every kind of bad dataset."""

import dataclasses
import json

import h5py
import numpy as np
import pytest

from sim.dataset import (
    HEADER,
    Dataset,
    DiskFullError,
    Expected,
    commit_episode,
    episode_path,
    read_info,
    remove_partials,
    required_keys,
    write_episode,
    write_info,
)
from sim.recorder import RecorderConfig, dataset_info, record_episode

CONFIG = RecorderConfig.with_image_size(16, time_limit_s=0.4)


@pytest.fixture(scope="module")
def episode():
    return record_episode("usb_insertion", seed=3, config=CONFIG).episode


@pytest.fixture
def root(tmp_path, episode):
    """A dataset directory holding the recorded episode."""
    write_info(tmp_path, dataset_info("usb_insertion", "default", 0, True, False, CONFIG))
    write_episode(tmp_path, episode)
    return tmp_path


def test_episode_file_layout(root, episode):
    with h5py.File(episode_path(root, 3)) as f:
        assert set(required_keys(("external", "a0_wrist"))) <= {
            k for g in f for k in (f"{g}/{n}" for n in f[g])
        }
        assert f["images/external"].compression == "lzf" and f["images/external"].chunks == (
            1,
            16,
            16,
            3,
        )
        assert f.attrs["format_version"] == 1 and json.loads(f.attrs["params"]) == episode.params
    info = json.loads((root / HEADER).read_text())
    assert (info["format"], info["control_hz"], info["image_hz"]) == ("fdl-demos", 100, 30)
    assert info["cameras"] == ["external", "a0_wrist"] and info["failed_seeds"] == []


def test_a_crash_mid_write_leaves_no_episode_under_the_final_name(tmp_path, episode, monkeypatch):
    original = h5py.Group.create_dataset

    def crash(self, name, *args, **kwargs):
        if name == "action/pos":
            raise KeyboardInterrupt("killed mid-write")
        return original(self, name, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", crash)
    with pytest.raises(KeyboardInterrupt):
        write_episode(tmp_path, episode)
    assert not episode_path(tmp_path, 3).exists()
    assert [p.name for p in remove_partials(tmp_path)] == ["episode_000003.h5.partial"]
    monkeypatch.undo()
    partial = write_episode(tmp_path, episode, commit=False)
    assert partial.exists() and not episode_path(tmp_path, 3).exists()
    assert commit_episode(tmp_path, 3) == episode_path(tmp_path, 3) and not partial.exists()


def test_a_full_disk_is_a_clear_error_and_leaves_no_partial_episode(tmp_path, episode, monkeypatch):
    import shutil

    import sim.dataset

    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(
        sim.dataset.shutil, "disk_usage", lambda path: usage._replace(free=10_000_000)
    )
    with pytest.raises(
        DiskFullError, match=r"has 10 MB free, an episode needs up to \d+ MB: free space"
    ):
        write_episode(tmp_path, episode)
    assert list(tmp_path.iterdir()) == []  # nothing written
    monkeypatch.undo()
    original = h5py.Group.create_dataset

    def out_of_space(self, name, *args, **kwargs):  # the disk fills up during the write
        if name == "action/pos":
            raise OSError(28, "No space left on device")
        return original(self, name, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", out_of_space)
    with pytest.raises(
        DiskFullError,
        match=r"writing episode_000003.h5.partial .* failed .*nothing of that episode",
    ):
        write_episode(tmp_path, episode)
    assert list(tmp_path.iterdir()) == []  # the partial file removed


def test_inconsistent_buffers_are_refused(tmp_path, episode):
    data = {
        **episode.data,
        "wrench": {**episode.data["wrench"], "true": episode["wrench/true"][:-1]},
    }
    with pytest.raises(ValueError, match=r"wrench/true has shape"):
        write_episode(tmp_path, dataclasses.replace(episode, data=data))
    assert not list(tmp_path.iterdir())


def test_missing_directory_or_header(tmp_path):
    with pytest.raises(FileNotFoundError, match="fdl collect"):
        Dataset(tmp_path / "nowhere")
    with pytest.raises(ValueError, match=f"{HEADER} is missing"):
        Dataset(tmp_path)
    (tmp_path / "file.h5").write_bytes(b"x")
    with pytest.raises(ValueError, match="is a file"):
        Dataset(tmp_path / "file.h5")


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda h: "{not json", "is corrupt"),
        (lambda h: json.dumps({**h, "format": "lerobot"}), "not an fdl-demos header"),
        (lambda h: json.dumps({**h, "format_version": 2}), "format_version 2"),
        (
            lambda h: json.dumps({k: v for k, v in h.items() if k != "cameras"}),
            r"missing keys \['cameras'\]",
        ),
    ],
)
def test_bad_header(root, edit, message):
    header = json.loads((root / HEADER).read_text())
    (root / HEADER).write_text(edit(header))
    with pytest.raises(ValueError, match=message):
        Dataset(root)


def test_mismatched_task(root):
    with pytest.raises(ValueError, match="holds task 'usb_insertion', not 'peg_in_hole'"):
        Dataset(root, task="peg_in_hole")


def test_non_hdf5_episode_file(root):
    episode_path(root, 8).write_text("not an hdf5 file")
    dataset = Dataset(root)
    with pytest.raises(
        ValueError, match="not a readable HDF5 episode.*rerun the same `fdl collect`"
    ):
        dataset.load(seed=8)
    with pytest.raises(ValueError, match="episode_000008.h5"):
        dataset.validate()


def test_missing_key(root):
    with h5py.File(episode_path(root, 3), "a") as f:
        del f["wrench/true"]
    with pytest.raises(ValueError, match=r"lacks \['wrench/true'\]"):
        Dataset(root).load(0)


def test_episode_of_another_task_or_version(root, episode):
    with h5py.File(episode_path(root, 3), "a") as f:
        f.attrs["format_version"] = 0
    with pytest.raises(ValueError, match="format_version 0"):
        Dataset(root).load(0)
    write_episode(root, dataclasses.replace(episode, task="peg_in_hole"))
    with pytest.raises(ValueError, match="does not belong to dataset.*task='peg_in_hole'"):
        Dataset(root).load(0)


def test_wrong_frame_size(root):
    info = read_info(root)
    write_info(root, dataclasses.replace(info, image_height=32, image_width=32))
    with pytest.raises(
        ValueError,
        match=r"images/external is uint8 \(\d+, 16, 16, 3\), expected uint8 \(\d+, 32, 32, 3\)",
    ):
        Dataset(root).load(0)


def test_validate_against_what_a_consumer_requires(root):
    dataset = Dataset(root)
    dataset.validate(
        Expected(
            task="usb_insertion",
            control_hz=100,
            image_hz=30,
            cameras=("external", "a0_wrist"),
            image_size=(16, 16),
            keys=("wrench/estimated", "images/a0_wrist"),
        )
    )
    with pytest.raises(
        ValueError, match=r"image_hz is 30, required 15.*cameras is \('external', 'a0_wrist'\)"
    ):
        dataset.validate(Expected(image_hz=15, cameras=("external",)))
    with pytest.raises(ValueError, match=r"required keys \['wrench/ft_sensor'\]"):
        dataset.validate(Expected(keys=("wrench/ft_sensor",)))


def test_validate_measures_rates_from_the_timestamps(root, episode):
    data = {
        **episode.data,
        "proprio": {**episode.data["proprio"], "time": episode["proprio/time"] * 2},
    }
    write_episode(root, dataclasses.replace(episode, data=data))
    with pytest.raises(ValueError, match="proprio measured at 50.00 Hz, declared 100 Hz"):
        Dataset(root).validate()


def test_empty_dataset_is_not_valid(root):
    episode_path(root, 3).unlink()
    assert len(Dataset(root)) == 0
    with pytest.raises(ValueError, match="no episodes"):
        Dataset(root).validate()
    with pytest.raises(ValueError, match="out of range"):
        Dataset(root).load(0)


def test_partial_files_are_not_episodes(root, episode):
    write_episode(root, dataclasses.replace(episode, seed=5), commit=False)
    dataset = Dataset(root)
    assert dataset.seeds == [3]
    np.testing.assert_array_equal(
        dataset.load(seed=3)["wrench/estimated"], episode["wrench/estimated"]
    )


def test_the_header_records_the_collections_approach_guard_and_a_consumer_can_require_it(root):
    # the controller's default
    assert json.loads((root / HEADER).read_text())["approach_guard"] is True
    Dataset(root).validate(Expected(approach_guard=True))
    with pytest.raises(ValueError, match="approach_guard is True, required False"):
        Dataset(root).validate(Expected(approach_guard=False))


def test_a_header_from_before_the_approach_guard_reads_as_collected_without_it(root):
    raw = json.loads((root / HEADER).read_text())
    del raw["approach_guard"]
    (root / HEADER).write_text(json.dumps(raw))
    assert read_info(root).approach_guard is False
    unguarded = RecorderConfig.with_image_size(16, approach_guard=False, time_limit_s=0.4)
    assert dataset_info(
        "usb_insertion", "default", 0, True, False, unguarded
    ) == dataclasses.replace(read_info(root), failed_seeds=[])
