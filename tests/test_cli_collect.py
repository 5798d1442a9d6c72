"""Collection end to end: the CLI's JSON line, resume, atomicity, determinism across workers,
experts, inspect."""

import json
import os
import shutil
import socket

import h5py
import numpy as np
import pytest

import sim
import sim.recorder
from fdl.cli import main
from sim.dataset import Dataset, episode_path, read_info
from sim.recorder import RecorderConfig, collect

# keep_failed runs: 0.3 s episodes, all failures
SHORT = RecorderConfig.with_image_size(16, time_limit_s=0.3)
# the usb expert finishes some seeds, not all
LIMITED = RecorderConfig.with_image_size(16, time_limit_s=5.0)


def _last_json(capsys) -> object:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def _collect_cli(out, *extra) -> int:
    return main(
        [
            "collect",
            "--task",
            "usb_insertion",
            "--episodes",
            "2",
            "--out",
            str(out),
            "--image-size",
            "32",
            *extra,
        ]
    )


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """A two-episode dataset made by the CLI (its summary line is tested separately)."""
    out = tmp_path_factory.mktemp("demos")
    assert _collect_cli(out) == 0
    return out


def test_collect_prints_its_summary_as_the_last_json_line(tmp_path, capsys):
    assert _collect_cli(tmp_path, "--episodes", "1", "--seed", "4") == 0
    summary = _last_json(capsys)
    assert set(summary) >= {"task", "episodes", "success_rate", "sim_seconds", "wall_seconds"}
    assert (summary["task"], summary["episodes"], summary["attempted"]) == ("usb_insertion", 1, 1)
    assert (
        summary["success_rate"] == 1.0
        and summary["sim_seconds"] > 1.0
        and summary["wall_seconds"] > 0
    )
    assert Dataset(tmp_path).seeds == [4]


def test_rerun_adds_only_the_missing_episodes(collected, tmp_path, capsys):
    out = tmp_path / "demos"
    shutil.copytree(collected, out)
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    seeds = Dataset(out).seeds
    assert len(seeds) == 2
    assert _collect_cli(out, "--episodes", "3") == 0
    assert _last_json(capsys)["episodes"] == 3
    dataset = Dataset(out)
    assert dataset.seeds[:2] == seeds and len(dataset.seeds) == 3 and dataset.seeds[2] > seeds[1]
    # not rewritten
    assert all(p.stat().st_mtime_ns == before[p.name] for p in dataset.episodes[:2])
    assert _collect_cli(out, "--episodes", "3") == 0  # nothing left to do
    assert _last_json(capsys)["sim_seconds"] == 0 and Dataset(out).seeds == dataset.seeds
    dataset.validate()


def test_rerun_with_other_settings_is_an_error(collected, capsys):
    assert _collect_cli(collected, "--variant", "unseen") == 2
    assert "variant: 'default' != 'unseen'" in capsys.readouterr().err
    assert _collect_cli(collected, "--image-size", "48") == 2
    assert "image_height: 32 != 48" in capsys.readouterr().err
    assert main(["collect", "--task", "nope", "--episodes", "1", "--out", str(collected)]) == 2
    assert "unknown task 'nope'" in capsys.readouterr().err


def test_collect_refuses_a_directory_that_is_not_a_dataset(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("someone's files")
    assert _collect_cli(tmp_path) == 2
    assert "holds no dataset.json" in capsys.readouterr().err
    assert _collect_cli(tmp_path / "notes.txt") == 2
    assert "is a file" in capsys.readouterr().err
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"]


def test_a_crash_mid_collection_leaves_whole_episodes_and_a_rerun_completes(tmp_path, monkeypatch):
    original, written = h5py.Group.create_dataset, []

    def crash_in_the_second_episode(self, name, *args, **kwargs):
        written.append(name)
        if name == "action/pos" and written.count(name) == 2:
            raise KeyboardInterrupt("killed mid-write")
        return original(self, name, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", crash_in_the_second_episode)
    with pytest.raises(KeyboardInterrupt):
        collect("usb_insertion", 3, tmp_path, keep_failed=True, progress=False, config=SHORT)
    monkeypatch.undo()
    assert Dataset(tmp_path).seeds == [0] and not episode_path(tmp_path, 1).exists()
    first = episode_path(tmp_path, 0).stat().st_mtime_ns
    # what a SIGKILL leaves behind
    (tmp_path / "episode_000001.h5.partial").write_bytes(b"left by a kill")
    summary = collect("usb_insertion", 3, tmp_path, keep_failed=True, progress=False, config=SHORT)
    assert Dataset(tmp_path).seeds == [0, 1, 2] and not list(tmp_path.glob("*.partial"))
    assert episode_path(tmp_path, 0).stat().st_mtime_ns == first
    # failures kept, none successful
    assert summary["episodes"] == 3 and summary["success_rate"] == 0.0
    Dataset(tmp_path).validate()


def test_a_second_collector_into_the_same_directory_is_refused_naming_the_holder(tmp_path):
    with sim.recorder._collection_lock(tmp_path):  # what a running `fdl collect` holds
        with pytest.raises(
            RuntimeError,
            match=rf"another process \(pid {os.getpid()} on host {socket.gethostname()}, "
            r"started \d{4}-",
        ):
            collect("usb_insertion", 1, tmp_path, keep_failed=True, progress=False, config=SHORT)
        assert [p.name for p in tmp_path.iterdir()] == [
            ".collect.lock"
        ]  # nothing collected, no header
    assert (
        collect("usb_insertion", 1, tmp_path, keep_failed=True, progress=False, config=SHORT)[
            "episodes"
        ]
        == 1
    )


def test_a_truncated_episode_is_set_aside_and_collected_again(tmp_path):
    collect("usb_insertion", 2, tmp_path, keep_failed=True, progress=False, config=SHORT)
    path = episode_path(tmp_path, 1)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # what a full disk or a copy cut short leaves
    with pytest.warns(UserWarning, match="unreadable"):
        summary = collect(
            "usb_insertion", 2, tmp_path, keep_failed=True, progress=False, config=SHORT
        )
    assert summary["episodes"] == 2 and Dataset(tmp_path).seeds == [0, 1]
    assert (tmp_path / "episode_000001.h5.unreadable").stat().st_size == len(data) // 2
    assert Dataset(tmp_path).load(1, images=False).seed == 1
    Dataset(tmp_path).validate()


def test_failed_seeds_are_recorded_and_never_rerun(tmp_path, monkeypatch):
    first = collect("usb_insertion", 2, tmp_path, progress=False, config=LIMITED)
    info, kept = read_info(tmp_path), Dataset(tmp_path).seeds
    assert len(kept) == 2 and info.failed_seeds, "the 5 s limit should fail some seeds"
    assert sorted(kept + info.failed_seeds) == list(range(first["attempted"]))
    assert first["success_rate"] == pytest.approx(2 / first["attempted"])
    calls, record = [], sim.recorder.record_episode
    monkeypatch.setattr(
        sim.recorder,
        "record_episode",
        lambda task, variant, seed, *a, **k: (
            calls.append(seed),
            record(task, variant, seed, *a, **k),
        )[1],
    )
    collect("usb_insertion", 3, tmp_path, progress=False, config=LIMITED)
    start = first["attempted"]
    assert calls == list(range(start, start + len(calls)))  # decided seeds were skipped
    assert Dataset(tmp_path).seeds[:2] == kept and len(Dataset(tmp_path)) == 3


def test_kept_seeds_do_not_depend_on_the_worker_count(tmp_path):
    runs = {w: tmp_path / f"w{w}" for w in (1, 2)}
    for workers, out in runs.items():
        collect("usb_insertion", 3, out, workers=workers, progress=False, config=LIMITED)
    one, two = Dataset(runs[1]), Dataset(runs[2])
    assert one.seeds == two.seeds and len(one.seeds) == 3
    assert read_info(runs[1]).failed_seeds == read_info(runs[2]).failed_seeds
    assert not list(runs[2].glob("*.partial"))  # episodes that raced ahead were dropped
    for i in range(3):
        a, b = one.load(i), two.load(i)
        np.testing.assert_array_equal(a["wrench/estimated"], b["wrench/estimated"])
        np.testing.assert_array_equal(a["images/a0_wrist"], b["images/a0_wrist"])


def test_experts_prints_json(capsys, monkeypatch):
    assert (
        main(["experts", "--task", "usb_insertion", "--episodes", "2", "--seed", "4", "--json"])
        == 0
    )
    result = _last_json(capsys)
    assert set(result) == {
        "task",
        "variant",
        "blind",
        "episodes",
        "success_rate",
        "mean_peak_force_n",
        "mean_peak_true_force_n",
        "mean_completion_s",
    }
    assert (result["episodes"], result["blind"]) == (2, False) and 0.0 <= result[
        "success_rate"
    ] <= 1.0
    assert result["mean_peak_force_n"] > 1.0
    monkeypatch.setattr(sim, "TASKS", ("usb_insertion",))
    assert (
        main(["experts", "--task", "all", "--episodes", "1", "--seed", "4", "--blind", "--json"])
        == 0
    )
    lines = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
    assert lines[-1] == lines[:-1] and lines[0]["blind"] is True


def test_inspect_summarizes_and_plots(collected, tmp_path, capsys):
    png = tmp_path / "episode.png"
    assert main(["inspect", str(collected), "--episode", "1", "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    assert "episodes   2 (2 successful)" in out and "external, a0_wrist" in out
    assert (
        "proprio              100.00" in out
        and "(declared 30)" in out
        and "wrench/estimated" in out
    )
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


def test_inspect_an_episode_out_of_range_is_an_error_with_the_valid_range(
    collected, tmp_path, capsys
):
    png = tmp_path / "episode.png"
    for extra in ([], ["--plot", str(png)]):
        for index in ("99", "2", "-1"):
            assert main(["inspect", str(collected), "--episode", index, *extra]) == 2
            out, err = capsys.readouterr()
            assert (
                f"episode {index} is out of range" in err
                and "valid --episode values are 0..1" in err
            ), err
            assert out == ""  # checked before the summary
    assert not png.exists()
    # in range, no plot: the summary only
    assert main(["inspect", str(collected), "--episode", "1"]) == 0
    assert "episodes   2" in capsys.readouterr().out


def test_inspect_plot_creates_no_directory(collected, tmp_path, capsys):
    missing = tmp_path / "a" / "b"
    assert main(["inspect", str(collected), "--plot", str(missing / "episode.png")]) == 2
    out, err = capsys.readouterr()
    assert f"directory {missing} does not exist: create it first" in err and out == ""
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "file").write_text("")
    assert main(["inspect", str(collected), "--plot", str(tmp_path / "file" / "episode.png")]) == 2
    assert f"directory {tmp_path / 'file'} is not a directory" in capsys.readouterr().err
    assert main(["inspect", str(collected), "--plot", str(tmp_path)]) == 2
    assert "is a directory: pass the path of the PNG file" in capsys.readouterr().err
    assert [p.name for p in tmp_path.iterdir()] == ["file"]
    missing.mkdir(parents=True)  # the rule: the directory exists (make demo creates it first)
    assert main(["inspect", str(collected), "--plot", str(missing / "episode.png")]) == 0
    assert (missing / "episode.png").is_file()


def test_inspect_a_bad_dataset_is_a_clear_error(tmp_path, capsys):
    assert main(["inspect", str(tmp_path)]) == 2
    assert "dataset.json is missing" in capsys.readouterr().err
