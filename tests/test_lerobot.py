"""LeRobotDataset v3.0 export and import (fdl.interop): the files against the HDF5 source, read back
with pyarrow and PyAV; the round trip; the mapping and its errors; joint torques; training on it."""

import json
import shutil
import sys
import tempfile
from pathlib import Path

import av
import numpy as np
import pyarrow.parquet as pq
import pytest
from recorded import record_dataset

from fdl.cli import main
from fdl.config import compose
from fdl.data.joint_torques import external_joint_torques, tcp_wrenches, urdf_chain
from fdl.interop import lerobot_format as fmt
from fdl.interop.lerobot_export import export_dataset
from fdl.interop.lerobot_import import Source, import_dataset, parse_map
from fdl.training import train
from sim import panda
from sim.dataset import Dataset

# bounds on the mean |decoded - source| (0-255) of a camera's frames; measured at 32 px on the test
# episodes: 1.8-3.0 (AV1, crf 30), 3.8-4.7 (h264, crf 23)
VIDEO_MAE, H264_MAE = 5.0, 7.0
F32 = dict(rtol=1e-6, atol=1e-6)  # the features are float32

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    return record_dataset(tmp_path_factory.mktemp("data"))


@pytest.fixture(scope="module")
def exported(source, tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot") / "usb"
    summary = export_dataset(source, out)
    print(f"export of {summary['rows']} rows: {summary['bytes']} bytes, {summary['seconds']} s")
    return out


def _rows(root):
    return pq.read_table(root / "data/chunk-000/file-000.parquet").to_pydict()


def _frames(path):
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        rate = int(stream.base_rate)
        return rate, np.stack([f.to_ndarray(format="rgb24") for f in container.decode(stream)])


def test_the_export_holds_the_hdf5_source_at_100_fps_with_the_30_hz_frames_held(source, exported):
    info = json.loads((exported / fmt.INFO).read_text())
    dataset = Dataset(source)
    episodes = [dataset.load(i) for i in range(len(dataset))]
    lengths = [len(e["proprio/time"]) for e in episodes]
    assert info["codebase_version"] == "v3.0" and info["fps"] == 100
    assert info["total_frames"] == sum(lengths) and info["total_episodes"] == 2
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["features"]["observation.state"]["shape"] == [22]
    assert info["features"]["observation.wrench"]["names"][:2] == ["a0.wrench.fx", "a0.wrench.fy"]
    assert info["features"]["observation.images.external"]["info"]["video.codec"] == "av1"
    rows = _rows(exported)
    assert rows["index"] == list(range(sum(lengths)))
    assert rows["frame_index"][: lengths[0]] == list(range(lengths[0]))
    first = slice(0, lengths[0])
    ep = episodes[0]
    np.testing.assert_allclose(rows["timestamp"][first], ep["proprio/time"], **F32)
    wrench = np.array(rows["observation.wrench"])[first]
    np.testing.assert_allclose(wrench, ep["wrench/estimated"][:, 0], **F32)
    state = np.array(rows["observation.state"])[first]
    np.testing.assert_allclose(state[:, :3], ep["proprio/tcp_pos"][:, 0], **F32)
    np.testing.assert_allclose(state[:, 8:15], ep["proprio/q"][:, 0], **F32)
    np.testing.assert_allclose(np.array(rows["action"])[first, :3], ep["action/pos"][:, 0], **F32)
    meta = pq.read_table(exported / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [m["dataset_to_index"] for m in meta] == list(np.cumsum(lengths))
    assert [m["fdl/seed"] for m in meta] == [0, 1] and meta[0]["fdl/success"] is False
    assert json.loads(meta[0]["fdl/params"]) == ep.params
    assert pq.read_table(exported / fmt.TASKS).to_pydict()["task"] == [ep.instruction]
    for camera in dataset.info.cameras:
        rate, frames = _frames(
            exported / f"videos/observation.images.{camera}/chunk-000/file-000.mp4"
        )
        assert rate == 100 and len(frames) == sum(lengths)
        held = ep[f"images/{camera}"][rows["observation.camera_frame_index"][first]]
        error = np.abs(frames[first].astype(float) - held).mean()
        print(f"{camera}: mean |decoded - source| = {error:.2f} of 255")
        assert error < VIDEO_MAE
    stats = json.loads((exported / fmt.STATS).read_text())
    assert np.shape(stats["observation.images.external"]["mean"]) == (3, 1, 1)
    assert stats["observation.state"]["count"] == [sum(lengths)]
    wrench = np.concatenate([e["wrench/estimated"][:, 0] for e in episodes])
    np.testing.assert_allclose(stats["observation.wrench"]["mean"], wrench.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats["observation.wrench"]["std"], wrench.std(0), rtol=1e-4)
    q = np.array([stats["observation.wrench"][k] for k in ("min", "q01", "q50", "q99", "max")])
    assert np.all(np.diff(q, axis=0) >= 0)  # the quantiles: LeRobot's envelope of the episodes


def test_export_then_import_gives_back_the_arrays_and_the_metadata(source, exported, tmp_path):
    summary = import_dataset(exported, tmp_path / "back")
    assert summary["filled"] == {} and summary["image_hz"] == 30.0
    a, b = Dataset(source), Dataset(tmp_path / "back")
    b.validate()
    assert b.info.mismatches(a.info) == []  # the same header
    for i in range(len(a)):
        x, y = a.load(i), b.load(i)
        assert (x.seed, x.success, x.params, x.safety) == (y.seed, y.success, y.params, y.safety)
        for group, arrays in x.data.items():
            for key, value in arrays.items():
                got = y.data[group][key]
                assert got.shape == value.shape, f"{group}/{key}"
                if group == "images" and key != "time":
                    assert np.abs(got.astype(float) - value).mean() < VIDEO_MAE
                else:
                    np.testing.assert_allclose(got, value, **F32, err_msg=f"{group}/{key}")


def test_the_import_resizes_the_frames_when_asked(exported, tmp_path):
    import_dataset(exported, tmp_path / "small", image_size=16)
    small = Dataset(tmp_path / "small")
    assert (small.info.image_height, small.info.image_width) == (16, 16)
    assert small.load(0)["images/external"].shape[1:] == (16, 16, 3)


def test_two_arms_go_out_and_come_back_arm_by_arm(tmp_path):
    source = record_dataset(tmp_path / "data", seconds=0.3, task="plug_insertion")
    export_dataset(source, tmp_path / "two")
    info = json.loads((tmp_path / "two" / fmt.INFO).read_text())
    assert info["features"]["observation.wrench"]["shape"] == [12]
    assert info["features"]["action"]["names"][8] == "a1.pos.x"
    assert import_dataset(tmp_path / "two", tmp_path / "back")["arms"] == 2
    a, b = Dataset(source).load(1), Dataset(tmp_path / "back").load(1)
    for key in ("proprio/tcp_pos", "proprio/tcp_rot", "wrench/estimated", "action/rot"):
        np.testing.assert_allclose(b[key], a[key], **F32, err_msg=key)
    assert np.abs(b["images/a1_wrist"].astype(float) - a["images/a1_wrist"]).mean() < VIDEO_MAE


def test_without_the_extra_the_commands_name_the_install(
    source, exported, tmp_path, monkeypatch, capsys
):
    monkeypatch.setitem(sys.modules, "av", None)  # as if not installed
    for argv in (
        ["export", "dataset", str(source), "--format", "lerobot", "--out", str(tmp_path / "a")],
        ["import", "lerobot", str(exported), "--out", str(tmp_path / "b")],
    ):
        assert main(argv) == 2
        assert "need av, in fdl's optional extra lerobot: pip install -e '.[lerobot]'" in (
            capsys.readouterr().err
        )
    assert not list(tmp_path.iterdir())  # nothing begun


def test_the_map_parses_slices_and_names_a_wrong_key_or_form():
    assert parse_map(["wrench=observation.ft[0:6]", "images.front=observation.images.cam"]) == {
        "wrench": Source("observation.ft", 0, 6),
        "images.front": Source("observation.images.cam"),
    }
    assert parse_map(["q=observation.state[8:]"])["q"] == Source("observation.state", 8, None)
    with pytest.raises(ValueError, match="did you mean 'wrench'"):
        parse_map(["wrnch=observation.ft"])
    with pytest.raises(ValueError, match="is not KEY=FEATURE"):
        parse_map(["wrench"])
    with pytest.raises(ValueError, match=r"is not FEATURE or FEATURE\[a:b\]"):
        parse_map(["wrench=observation.ft[0-6]"])


def test_what_fdl_needs_and_the_dataset_lacks_is_an_error_naming_the_feature_and_the_flag(
    exported, tmp_path, capsys
):
    out = tmp_path / "imported"
    with pytest.raises(ValueError, match=r"no feature 'observation.ft' for fdl's wrench.*--map wr"):
        import_dataset(exported, out, parse_map(["wrench=observation.ft"]))
    with pytest.raises(ValueError, match=r"takes 3 values per arm.*--map tcp_pos="):
        import_dataset(exported, out, parse_map(["tcp_pos=observation.state[0:4]"]))
    with pytest.raises(ValueError, match=r"no feature 'observation.qvel' for fdl's qd"):
        import_dataset(exported, out, parse_map(["qd=observation.qvel"]))  # optional, but named
    own = tmp_path / "own_state"  # a recording whose observation.state is its own (joint angles)
    shutil.copytree(exported, own)
    info = json.loads((own / fmt.INFO).read_text())
    info["features"]["observation.state"]["names"] = [f"joint{i}" for i in range(22)]
    (own / fmt.INFO).write_text(json.dumps(info))
    with pytest.raises(ValueError, match=r"'observation.state' is not fdl's.*--map tcp_pos="):
        import_dataset(own, out)
    argv = ["import", "lerobot", str(exported), "--out", str(out), "--map", "images.top=obs.top"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "no video feature 'obs.top'" in err and "--map images.top=FEATURE" in err
    assert err.count("\n") == 1 and not out.exists()


def test_joint_torques_become_the_wrench_through_the_urdf(source, exported, tmp_path):
    """A recording with joint torques instead of a wrench (TA-VLA's observation.effort): the import
    turns J(q)^T w back into w through the Panda URDF."""
    root = tmp_path / "torques"
    shutil.copytree(exported / "meta", root / "meta")
    (root / "videos").symlink_to(exported / "videos")
    info = json.loads((root / fmt.INFO).read_text())
    info["features"]["ext_tau"] = {"dtype": "float32", "shape": [7], "names": None}
    del info["features"][fmt.WRENCH]
    (root / fmt.INFO).write_text(json.dumps(info))
    data = pq.read_table(exported / "data/chunk-000/file-000.parquet")
    state, wrench = (np.array(data[k].to_pylist()) for k in ("observation.state", fmt.WRENCH))
    torques = external_joint_torques(state[:, None, 8:15], wrench[:, None])[:, 0]
    data = data.drop_columns([fmt.WRENCH]).append_column("ext_tau", [torques.tolist()])
    (root / "data/chunk-000").mkdir(parents=True)
    pq.write_table(data, root / "data/chunk-000/file-000.parquet")
    urdf = tmp_path / "panda.urdf"
    urdf.write_text(panda.panda_urdf())
    mapping = parse_map(["joint_torques=ext_tau"])
    import_dataset(root, tmp_path / "out", mapping, urdf=urdf, end_link="tcp")
    got = Dataset(tmp_path / "out").load(0)["wrench/estimated"]
    want = Dataset(source).load(0)["wrench/estimated"]
    assert np.abs(got - want).max() < 1e-3  # the damped least squares' bias (lambda = 1e-3)
    with pytest.raises(ValueError, match="together with --urdf ROBOT.urdf and --end-link"):
        import_dataset(root, tmp_path / "again", mapping)


def test_the_damped_least_squares_inverts_the_transposed_jacobian():
    urdf = panda.panda_urdf()
    rng = np.random.default_rng(0)
    q = np.array([0.0, -0.5, 0.0, -2.0, 0.0, 1.5, 0.8]) + 0.3 * rng.normal(size=(5, 2, 7))
    wrench = rng.normal(size=(5, 2, 6)) * [10, 10, 10, 1, 1, 1]
    tau = external_joint_torques(q, wrench)
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "p.urdf").write_text(urdf)
        chain = urdf_chain(Path(d) / "p.urdf", "tcp")
        with pytest.raises(ValueError, match="no chain to a link 'hand_tcp'.*--end-link"):
            urdf_chain(Path(d) / "p.urdf", "hand_tcp")
    assert np.abs(tcp_wrenches(chain, q, tau) - wrench).max() < 1e-3


def test_episodes_spread_over_several_files_come_back_the_same(source, tmp_path, monkeypatch):
    monkeypatch.setattr(fmt, "DATA_FILE_MB", 0)  # every file closes after one episode
    monkeypatch.setattr(fmt, "VIDEO_FILE_MB", 0)
    export_dataset(source, tmp_path / "split", codec="h264")
    assert (tmp_path / "split/data/chunk-000/file-001.parquet").is_file()
    assert (tmp_path / "split/videos/observation.images.external/chunk-000/file-001.mp4").is_file()
    import_dataset(tmp_path / "split", tmp_path / "back")
    a, b = Dataset(source).load(1), Dataset(tmp_path / "back").load(1)
    np.testing.assert_allclose(b["wrench/estimated"], a["wrench/estimated"], **F32)
    assert np.abs(b["images/external"].astype(float) - a["images/external"]).mean() < H264_MAE


def test_an_imported_dataset_trains_stage_1(exported, tmp_path):
    data_root = tmp_path / "data"
    data_root.mkdir()
    assert (
        main(
            [
                "import",
                "lerobot",
                str(exported),
                "--out",
                str(data_root / "usb_insertion-default-32px"),
            ]
        )
        == 0
    )
    cfg = compose(
        ["smoke"],
        [
            f"run.root={tmp_path}/runs",
            f"data.root={data_root}",
            "data.episodes=2",
            "data.image_size=32",
            "model.horizon=6",
            "trainer.progress_bar=false",
            "stage1.max_steps=1",
            "stage1.warmup_steps=0",
            "stage1.val_every_steps=1",
        ],
    )
    metrics = train("stage1", cfg)
    assert metrics["steps"] == 1 and np.isfinite(metrics["val/flow_loss"])
