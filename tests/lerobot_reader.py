"""A LeRobotDataset read by LeRobot's own LeRobotDataset class, and what it saw (make test-lerobot).

Run by tests/test_lerobot_reader.py in .venv-lerobot, never imported by fdl or its tests:

    .venv-lerobot/bin/python tests/lerobot_reader.py DATASET_DIR OUT.npz

OUT.npz holds the dataset's length, fps, episode count, the task of every row, every non-video
feature of every row (as LeRobot returns them), every camera frame (uint8, LeRobot's [0, 1] floats
times 255) and one delta_timestamps window of the wrench (the last 100 ms at 100 Hz, with LeRobot's
padding mask).

The reader is the standalone lerobot-dataset package (import name ledataset: LeRobot's dataset code
without its torch pin), decoding with torchcodec, LeRobot's default backend. ledataset imports
torchvision at the top of two modules, for image transforms and for the pyav backend's VideoReader
(which torchvision >= 0.24 no longer has); a video dataset read through torchcodec uses neither.
torchvision's CPU build is published only on PyTorch's own index, so this script puts an empty
module in its place: any use of it would fail loudly.
"""

import json
import sys
import types

import datasets  # noqa: F401  (first: it looks torchvision up and finds none)
import numpy as np

stand_in = types.ModuleType("torchvision")
stand_in.transforms = types.ModuleType("torchvision.transforms")
sys.modules.update({"torchvision": stand_in, "torchvision.transforms": stand_in.transforms})

from ledataset.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

WINDOW_S = [-0.1 + 0.01 * i for i in range(11)]


def main(root: str, out: str) -> None:
    dataset = LeRobotDataset("fdl/export", root=root, video_backend="torchcodec")
    windowed = LeRobotDataset(
        "fdl/export",
        root=root,
        video_backend="torchcodec",
        delta_timestamps={"observation.wrench": WINDOW_S},
    )
    cameras = dataset.meta.video_keys
    rows = [dataset[i] for i in range(len(dataset))]
    numeric = [k for k in rows[0] if k not in cameras and k != "task"]
    arrays = {f"row/{k}": np.stack([np.asarray(r[k]) for r in rows]) for k in numeric}
    for camera in cameras:
        frames = np.stack([r[camera].numpy() for r in rows])  # (N, 3, H, W) float in [0, 1]
        arrays[f"video/{camera}"] = np.round(frames * 255).astype(np.uint8).transpose(0, 2, 3, 1)
    last = windowed[len(windowed) - 1]
    first = windowed[0]
    arrays["window/last"] = last["observation.wrench"].numpy()
    arrays["window/first_pad"] = first["observation.wrench_is_pad"].numpy()
    meta = {
        "len": len(dataset),
        "fps": dataset.fps,
        "episodes": dataset.num_episodes,
        "cameras": cameras,
        "tasks": [r["task"] for r in rows],
        "shapes": {k: list(v["shape"]) for k, v in dataset.features.items()},
        "video_fps": {k: dataset.features[k]["info"]["video.fps"] for k in cameras},
        "stats": sorted(dataset.meta.stats),
    }
    np.savez(out, meta=json.dumps(meta), **arrays)


if __name__ == "__main__":
    main(*sys.argv[1:3])
