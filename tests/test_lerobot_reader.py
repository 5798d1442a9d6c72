"""fdl's LeRobot export read by LeRobot's own LeRobotDataset (make test-lerobot builds its venv).

The reader runs in .venv-lerobot (tests/lerobot_reader.py), a process of its own: fdl never imports
LeRobot. What it returns is checked against the HDF5 source: rows, fps, shapes, every value, the
frames (within the codec's loss) and a 100 Hz delta_timestamps window of the wrench.
"""

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from recorded import record_dataset

from fdl.conventions.timing import hold_index
from fdl.interop.lerobot_export import export_dataset
from sim.dataset import Dataset

ROOT = Path(__file__).resolve().parents[1]
READER = ROOT / ".venv-lerobot" / "bin" / "python"
VIDEO_MAE = 5.0  # as tests/test_lerobot.py: mean |decoded - source| of a camera, 0-255

pytestmark = pytest.mark.lerobot


def test_lerobots_reader_sees_the_source(tmp_path):
    if not READER.exists():
        pytest.fail("LeRobot's reader is not installed: run `make test-lerobot`, which builds it")
    source = record_dataset(tmp_path / "data")
    export_dataset(source, tmp_path / "usb")
    env = {**os.environ, "HF_HOME": str(tmp_path / "hf"), "HF_HUB_OFFLINE": "1"}
    out = tmp_path / "read.npz"
    script = ROOT / "tests" / "lerobot_reader.py"
    done = subprocess.run([READER, script, tmp_path / "usb", out], env=env, capture_output=True)
    assert done.returncode == 0, done.stderr.decode()[-3000:]
    read = np.load(out)
    meta = json.loads(str(read["meta"]))
    dataset = Dataset(source)
    episodes = [dataset.load(i) for i in range(len(dataset))]
    time = np.concatenate([e["proprio/time"] for e in episodes])
    column = {
        "observation.wrench": np.concatenate([e["wrench/estimated"][:, 0] for e in episodes]),
        "observation.wrench_true": np.concatenate([e["wrench/true"][:, 0] for e in episodes]),
        "observation.effort": np.concatenate([e["proprio/tau"][:, 0] for e in episodes]),
        "action": np.concatenate([e["action/pos"][:, 0] for e in episodes]),
    }
    state = read["row/observation.state"]
    print(
        f"LeRobotDataset: {meta['len']} rows, {meta['episodes']} episodes, {meta['fps']} fps, "
        f"cameras {meta['cameras']}, video fps {meta['video_fps']}, shapes {meta['shapes']}"
    )
    assert meta["len"] == len(time) and meta["episodes"] == 2 and meta["fps"] == 100
    assert set(meta["video_fps"].values()) == {100}
    assert meta["shapes"]["observation.state"] == [22] and meta["shapes"]["action"] == [8]
    assert set(meta["tasks"]) == {episodes[0].instruction}
    np.testing.assert_allclose(read["row/timestamp"], time, atol=1e-6)
    for key, want in column.items():
        np.testing.assert_allclose(
            read[f"row/{key}"][:, : want.shape[1]], want, rtol=1e-6, atol=1e-6
        )
    pos = np.concatenate([e["proprio/tcp_pos"][:, 0] for e in episodes])
    np.testing.assert_allclose(state[:, :3], pos, rtol=1e-6, atol=1e-6)
    for camera in dataset.info.cameras:
        frames = read[f"video/observation.images.{camera}"]
        held = np.concatenate(
            [
                e[f"images/{camera}"][hold_index(e["images/time"], e["proprio/time"])[0]]
                for e in episodes
            ]
        )
        error = np.abs(frames.astype(float) - held).mean()
        print(f"{camera}: {len(frames)} frames, mean |decoded - source| = {error:.2f} of 255")
        assert frames.shape == held.shape and error < VIDEO_MAE
    last = episodes[-1]["wrench/estimated"][-11:, 0]
    np.testing.assert_allclose(read["window/last"], last, rtol=1e-6, atol=1e-6)
    assert read["window/first_pad"].tolist() == [True] * 10 + [False]
