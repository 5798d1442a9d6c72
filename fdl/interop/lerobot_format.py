"""The LeRobotDataset v3.0 layout as fdl writes and reads it: paths, fdl's features, statistics.

    DIR/meta/info.json                       codebase_version "v3.0", fps, features, path templates
    DIR/meta/tasks.parquet                   task (the instruction), task_index
    DIR/meta/episodes/chunk-000/file-000.parquet   one row per episode: its rows, video spans,
                                             stats/..., fdl's per-episode metadata (EPISODE_META)
    DIR/meta/stats.json                      per feature min, max, mean, std, q01 ... q99, count
    DIR/data/chunk-CCC/file-FFF.parquet      one row per control tick: index, episode_index,
                                             frame_index, timestamp, task_index, the features below
    DIR/videos/<key>/chunk-CCC/file-FFF.mp4  each camera at the rows' rate, many episodes per file

Rows are the 100 Hz control ticks; the videos run at the same fps and hold, at each row, the latest
camera frame (zero-order hold, as a real camera polled at the control rate does), because LeRobot's
reader decodes a video frame at every row's own timestamp. `observation.camera_frame_index` names
the camera frame a row holds, so the 30 Hz frames come back exactly. Per-arm features hold A equal
blocks, arm by arm:

    observation.state   A x 22: TCP position (3, m), quaternion x y z w (4), gripper (1),
                        joint positions q (7, rad), joint velocities qd (7, rad/s)
    observation.effort  A x 7: the joint torques the controller commanded (N*m)
    observation.wrench  A x 6: the estimated end-effector wrench [f; tau] (N, N*m, arm base frame)
    observation.wrench_true  A x 6: the simulator's true contact wrench (simulator only)
    action              A x 8: commanded TCP position (3), quaternion x y z w (4), gripper (1)

DEFAULT_MAP states the same layout as fdl import's mapping (KEY=FEATURE[a:b], slices within an arm's
block).
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path

import numpy as np

CODEBASE_VERSION = "v3.0"
INSTALL = "pip install -e '.[lerobot]'"
INFO = "meta/info.json"
STATS = "meta/stats.json"
TASKS = "meta/tasks.parquet"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
CHUNKS_SIZE = 1000  # files per chunk directory (LeRobot's default)
DATA_FILE_MB = 100  # a data file is closed once it holds this much (LeRobot's default)
VIDEO_FILE_MB = 200  # likewise a video file
MB = 1024 * 1024

IMAGE_PREFIX = "observation.images."
FRAME_INDEX = "observation.camera_frame_index"
STATE, EFFORT, ACTION = "observation.state", "observation.effort", "action"
WRENCH, TRUE_WRENCH = "observation.wrench", "observation.wrench_true"
XYZ, QUAT, AXES = ("x", "y", "z"), ("qx", "qy", "qz", "qw"), ("fx", "fy", "fz", "tx", "ty", "tz")
JOINTS = tuple(f"joint{j + 1}" for j in range(7))
# feature -> per-arm parts (import slot, name, components); the slot is its --map key
PARTS: dict[str, tuple[tuple[str, str, tuple[str, ...]], ...]] = {
    STATE: (
        ("tcp_pos", "tcp_pos", XYZ),
        ("tcp_rot", "tcp_quat", QUAT),
        ("gripper", "gripper", ("",)),
        ("q", "q", JOINTS),
        ("qd", "qd", JOINTS),
    ),
    EFFORT: (("tau", "tau", JOINTS),),
    WRENCH: (("wrench", "wrench", AXES),),
    TRUE_WRENCH: (("true_wrench", "true_wrench", AXES),),
    ACTION: (
        ("action_pos", "pos", XYZ),
        ("action_rot", "quat", QUAT),
        ("action_gripper", "gripper", ("",)),
    ),
}
# fdl's per-episode metadata, columns fdl/<name> of meta/episodes (params and safety as JSON text)
EPISODE_META = (
    "task",
    "variant",
    "seed",
    "success",
    "blind",
    "duration_s",
    "image_hz",
    "approach_guard",
)
EPISODE_JSON = ("params", "safety")


def _default_map() -> dict[str, str]:
    out = {}
    for feature, parts in PARTS.items():
        start = 0
        for slot, _, components in parts:
            out[slot] = f"{feature}[{start}:{start + len(components)}]"
            start += len(components)
    return out


DEFAULT_MAP = _default_map()


def width(feature: str) -> int:
    """Values per arm of one of fdl's per-arm features."""
    return sum(len(components) for *_, components in PARTS[feature])


def names(feature: str, n_arms: int) -> list[str]:
    """Component names of a per-arm feature, arm by arm: "a0.tcp_pos.x", "a1.q.joint7"."""
    return [
        f"a{a}.{name}" + (f".{c}" if c else "")
        for a in range(n_arms)
        for _, name, components in PARTS[feature]
        for c in components
    ]


def is_fdl_layout(key: str, feature: dict) -> bool:
    """Whether a dataset's feature `key` is fdl's per-arm feature of that name (by its names)."""
    n = len(feature.get("names") or [])
    return (
        key in PARTS
        and n > 0
        and n % width(key) == 0
        and feature["names"] == names(key, n // width(key))
    )


def require(name: str):
    """The optional module `name` (pyarrow, av), or a ModuleNotFoundError naming the install."""
    try:
        return importlib.import_module(name)
    except ImportError:
        raise ModuleNotFoundError(
            f"LeRobot datasets need {name}, in fdl's optional extra lerobot: {INSTALL}"
        ) from None


def require_extra() -> None:
    """Fail before any work when the extra lerobot is not installed."""
    for name in ("pyarrow.parquet", "av"):
        require(name)


def chunk_file(file_number: int) -> dict[str, int]:
    """The chunk and file indices of the `file_number`-th file of one kind (CHUNKS_SIZE a chunk)."""
    return {"chunk_index": file_number // CHUNKS_SIZE, "file_index": file_number % CHUNKS_SIZE}


QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's, stored as q01 ... q99


def feature_stats(values: np.ndarray, axes: tuple[int, ...] = (0,)) -> dict[str, np.ndarray]:
    """LeRobot's statistics of (N, ...) values over `axes`: min, max, mean, std, the QUANTILES
    (q01 ... q99) and count (1,); images (N, 3, H, W) over (0, 2, 3) give (3, 1, 1) per channel."""
    x = np.asarray(values, np.float64)
    if x.ndim == 1:
        x = x[:, None]  # a scalar feature has shape (1,)
    keep = len(axes) > 1
    out = {
        name: getattr(x, name)(axis=axes, keepdims=keep) for name in ("min", "max", "mean", "std")
    }
    quantiles = np.quantile(x, QUANTILES, axis=axes, keepdims=keep)
    out.update({f"q{round(q * 100):02d}": v for q, v in zip(QUANTILES, quantiles, strict=True)})
    return {**{k: v[0] if keep else v for k, v in out.items()}, "count": np.array([len(x)])}


def aggregate_stats(per_episode: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The statistics of the union of episodes as LeRobot aggregates them: the pooled mean and
    variance, and for each quantile the envelope of the episodes' (the least of q01 ... q50, the
    greatest of q90 and q99), since a quantile of a union is not found from its parts'."""
    counts = np.array([s["count"][0] for s in per_episode], np.float64)
    weights = counts / counts.sum()
    shape = (-1,) + (1,) * per_episode[0]["mean"].ndim
    means = np.stack([s["mean"] for s in per_episode])
    mean = (weights.reshape(shape) * means).sum(0)
    second = np.stack([s["std"] ** 2 + s["mean"] ** 2 for s in per_episode])
    out = {
        "min": np.min([s["min"] for s in per_episode], axis=0),
        "max": np.max([s["max"] for s in per_episode], axis=0),
        "mean": mean,
        "std": np.sqrt(np.maximum((weights.reshape(shape) * second).sum(0) - mean**2, 0.0)),
        "count": np.array([int(counts.sum())]),
    }
    for q in QUANTILES:
        key, envelope = f"q{round(q * 100):02d}", np.min if q <= 0.5 else np.max
        out[key] = envelope([s[key] for s in per_episode], axis=0)
    return out


def write_json(path: Path, content: dict) -> None:
    """`content` as LeRobot writes its metadata: keys in their order (info.json's features order the
    cameras), not sorted as fdl.runs.write_json_atomic sorts them; the export is renamed into place
    whole, so the file needs no atomic write of its own."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(content, indent=4) + "\n")
