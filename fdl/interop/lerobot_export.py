"""An fdl dataset written as a LeRobotDataset v3.0 (the layout: fdl.interop.lerobot_format).

    summary = export_dataset("data/usb_insertion-default-64px", "exports/usb", codec="libsvtav1")
    # {"out", "episodes", "rows", "fps", "cameras", "codec", "bytes", "seconds"}

Every episode becomes one row per control tick (its proprio/wrench/action time, which must coincide
and lie on the 1/fps grid); rows before an episode's first camera frame show that frame. The
instruction is the LeRobot task; fdl's header and episode attributes that LeRobot has no place for
(task, variant, seed, success, hidden contact parameters, safety report, camera rate, approach
guard) are columns `fdl/...` of meta/episodes. The directory is written under OUT.partial and
renamed into place when complete, so a kill never leaves a half dataset under OUT. Data and video
files are closed and the next one begun once they hold DATA_FILE_MB / VIDEO_FILE_MB.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from fdl.conventions.timing import hold_index
from fdl.interop import lerobot_format as fmt
from fdl.interop.video import VideoWriter, video_info
from sim.dataset import Dataset, DatasetInfo, Episode

GRID_TOLERANCE_S = 1e-4  # LeRobot's tolerance between a row's timestamp and its frame's


def _quat(rot: np.ndarray) -> np.ndarray:
    """(N, A, 3, 3) rotation matrices -> (N, A, 4) quaternions x y z w."""
    return Rotation.from_matrix(rot.reshape(-1, 3, 3)).as_quat().reshape(*rot.shape[:-2], 4)


def _per_arm(*parts: np.ndarray) -> np.ndarray:
    """(N, A, k_i) parts -> (N, A * sum k_i) float32, arm by arm."""
    block = np.concatenate([p.reshape(*p.shape[:2], -1) for p in parts], axis=-1)
    return block.reshape(len(block), -1).astype(np.float32)


def episode_rows(episode: Episode, fps: int) -> dict[str, np.ndarray]:
    """The per-row features of one episode (N control ticks): timestamp (N,), frame_index (N,), the
    camera frame each row holds (N,), and the per-arm features of fmt.PARTS, each (N, A * width)."""
    t = np.asarray(episode["proprio/time"], np.float64)
    for group in ("wrench", "action"):
        if not np.allclose(episode[f"{group}/time"], t, rtol=0, atol=1e-9):
            raise ValueError(
                f"episode {episode.seed}: {group}/time differs from proprio/time; a LeRobot row "
                "holds all streams of one control tick, so they must share their timestamps"
            )
    ticks = np.arange(len(t))
    if np.abs(t - ticks / fps).max() > GRID_TOLERANCE_S:
        raise ValueError(
            f"episode {episode.seed}: its control ticks are not k/{fps} s from 0; LeRobot rows lie "
            "on that grid (resample the episode first)"
        )
    held, _ = hold_index(np.asarray(episode["images/time"], np.float64), t)
    return {
        "timestamp": t.astype(np.float32),
        "frame_index": ticks,
        fmt.FRAME_INDEX: held,
        fmt.STATE: _per_arm(
            episode["proprio/tcp_pos"],
            _quat(episode["proprio/tcp_rot"]),
            episode["proprio/gripper"][..., None],
            episode["proprio/q"],
            episode["proprio/qd"],
        ),
        fmt.EFFORT: _per_arm(episode["proprio/tau"]),
        fmt.WRENCH: _per_arm(episode["wrench/estimated"]),
        fmt.TRUE_WRENCH: _per_arm(episode["wrench/true"]),
        fmt.ACTION: _per_arm(
            episode["action/pos"],
            _quat(episode["action/rot"]),
            episode["action/gripper"][..., None],
        ),
    }


def features(info: DatasetInfo, video_infos: dict[str, dict]) -> dict[str, dict]:
    """meta/info.json's features: fdl's per-arm features, the camera videos, the index columns."""
    out = {
        key: {
            "dtype": "float32",
            "shape": [fmt.width(key) * info.n_arms],
            "names": fmt.names(key, info.n_arms),
        }
        for key in fmt.PARTS
    }
    for camera in info.cameras:
        out[fmt.IMAGE_PREFIX + camera] = {
            "dtype": "video",
            "shape": [info.image_height, info.image_width, 3],
            "names": ["height", "width", "channels"],
            "info": video_infos[camera],
        }
    scalars = {fmt.FRAME_INDEX: "int64", "timestamp": "float32", "frame_index": "int64"}
    scalars.update({"episode_index": "int64", "index": "int64", "task_index": "int64"})
    out.update({k: {"dtype": d, "shape": [1], "names": None} for k, d in scalars.items()})
    return out


class _Files:
    """The data file and one video file per camera being written, each rolled over at its limit."""

    def __init__(self, root: Path, info: DatasetInfo, fps: int, codec: str):
        self.root, self.info, self.fps, self.codec = root, info, fps, codec
        self.data_number, self.data_writer, self.data_path = 0, None, None
        self.videos: dict[str, tuple[int, VideoWriter]] = {}
        self.video_infos: dict[str, dict] = {}

    def write_rows(self, table) -> dict:
        pq = fmt.require("pyarrow.parquet")
        if self.data_writer is None:
            self.data_path = self.root / fmt.DATA_PATH.format(**fmt.chunk_file(self.data_number))
            self.data_path.parent.mkdir(parents=True, exist_ok=True)
            self.data_writer = pq.ParquetWriter(self.data_path, table.schema, compression="snappy")
        self.data_writer.write_table(table)
        where = {f"data/{k}": v for k, v in fmt.chunk_file(self.data_number).items()}
        if self.data_path.stat().st_size >= fmt.DATA_FILE_MB * fmt.MB:
            self.data_writer.close()
            self.data_writer, self.data_number = None, self.data_number + 1
        return where

    def write_video(self, camera: str, frames: np.ndarray) -> dict:
        key = fmt.IMAGE_PREFIX + camera
        number, writer = self.videos.get(camera, (0, None))
        if writer is None:
            path = self.root / fmt.VIDEO_PATH.format(video_key=key, **fmt.chunk_file(number))
            writer = VideoWriter(path, self.fps, self.codec, *frames.shape[1:3])
        start = writer.frames
        writer.write(frames)
        where = {f"videos/{key}/{k}": v for k, v in fmt.chunk_file(number).items()}
        where[f"videos/{key}/from_timestamp"] = start / self.fps
        where[f"videos/{key}/to_timestamp"] = writer.frames / self.fps
        self.videos[camera] = (number, writer)
        if writer.path.stat().st_size >= fmt.VIDEO_FILE_MB * fmt.MB:
            self._close_video(camera)
            self.videos[camera] = (number + 1, None)
        return where

    def _close_video(self, camera: str) -> None:
        writer = self.videos[camera][1]
        writer.close()
        self.video_infos.setdefault(camera, video_info(writer.path))

    def close(self) -> None:
        if self.data_writer is not None:
            self.data_writer.close()
        for camera, (_, writer) in self.videos.items():
            if writer is not None:
                self._close_video(camera)


def _table(rows: dict[str, np.ndarray], first_index: int, episode_index: int, task_index: int):
    pa = fmt.require("pyarrow")
    n = len(rows["timestamp"])
    columns = {
        "index": pa.array(np.arange(first_index, first_index + n)),
        "episode_index": pa.array(np.full(n, episode_index)),
        "task_index": pa.array(np.full(n, task_index)),
    }
    for key, value in rows.items():
        flat = pa.array(value.reshape(-1))
        columns[key] = (
            pa.FixedSizeListArray.from_arrays(flat, value.shape[1]) if value.ndim == 2 else flat
        )
    return pa.table(columns)


def _stats_columns(rows: dict[str, np.ndarray], frames: dict[str, np.ndarray], index: dict) -> dict:
    """Per-episode statistics of every feature: {feature: stats}; images per channel in [0, 1]."""
    stats = {key: fmt.feature_stats(value) for key, value in {**rows, **index}.items()}
    for camera, images in frames.items():
        chw = images.transpose(0, 3, 1, 2) / 255.0
        stats[fmt.IMAGE_PREFIX + camera] = fmt.feature_stats(chw, axes=(0, 2, 3))
    return stats


def _write_tasks(root: Path, tasks: list[str]) -> None:
    """meta/tasks.parquet: the task strings as pandas' index "task" (LeRobot's) and task_index."""
    pa, pq = fmt.require("pyarrow"), fmt.require("pyarrow.parquet")
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
    }
    table = pa.table(
        {"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks)}
    )
    (root / fmt.TASKS).parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(
        table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), root / fmt.TASKS
    )


def _write_episodes(root: Path, episodes: list[dict]) -> None:
    pa, pq = fmt.require("pyarrow"), fmt.require("pyarrow.parquet")
    columns = {key: [e[key] for e in episodes] for key in episodes[0]}
    path = root / fmt.EPISODES_PATH.format(**fmt.chunk_file(0))
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table({k: pa.array(v) for k, v in columns.items()}), path)


def _episode_meta(episode: Episode, info: DatasetInfo) -> dict:
    meta = {
        "task": info.task,
        "variant": episode.variant,
        "seed": episode.seed,
        "success": episode.success,
        "blind": episode.blind,
        "duration_s": episode.duration_s,
        "image_hz": info.image_hz,
        "approach_guard": info.approach_guard,
    }
    meta.update({k: json.dumps(getattr(episode, k)) for k in fmt.EPISODE_JSON})
    return {f"fdl/{k}": meta[k] for k in (*fmt.EPISODE_META, *fmt.EPISODE_JSON)}


def export_dataset(source: str | Path, out: str | Path, codec: str = "libsvtav1") -> dict:
    """Write the fdl dataset `source` as a LeRobotDataset v3.0 directory `out` (a new one)."""
    start = time.perf_counter()
    fmt.require_extra()
    dataset, out = Dataset(source), Path(out)
    info = dataset.info
    if out.exists():
        raise ValueError(f"{out} exists; choose another --out or delete it")
    if not len(dataset):
        raise ValueError(f"dataset {dataset.path} has no episodes; collect some with `fdl collect`")
    fps = int(round(info.control_hz))
    if fps != info.control_hz:
        raise ValueError(
            f"LeRobot needs an integer fps; {dataset.path} runs at {info.control_hz} Hz"
        )
    partial = out.with_name(out.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    files, tasks, episodes, rows_written = _Files(partial, info, fps, codec), [], [], 0
    try:
        for index in range(len(dataset)):
            episode = dataset.load(index)
            rows = episode_rows(episode, fps)
            if episode.instruction not in tasks:
                tasks.append(episode.instruction)
            task_index = tasks.index(episode.instruction)
            table = _table(rows, rows_written, index, task_index)
            record = {"episode_index": index, "tasks": [episode.instruction], "length": len(table)}
            record.update(files.write_rows(table))
            record.update(
                dataset_from_index=rows_written, dataset_to_index=rows_written + len(table)
            )
            frames = {c: episode[f"images/{c}"] for c in info.cameras}
            for camera in info.cameras:
                record.update(files.write_video(camera, frames[camera][rows[fmt.FRAME_INDEX]]))
            record.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
            index_columns = {
                k: table[k].to_numpy() for k in ("index", "episode_index", "task_index")
            }
            stats = _stats_columns(rows, frames, index_columns)
            record.update(
                {f"stats/{f}/{k}": v.tolist() for f, s in stats.items() for k, v in s.items()}
            )
            record.update(_episode_meta(episode, info))
            episodes.append((record, stats))
            rows_written += len(table)
    finally:
        files.close()
    _write_tasks(partial, tasks)
    _write_episodes(partial, [record for record, _ in episodes])
    names = list(episodes[0][1])
    stats = {f: fmt.aggregate_stats([s[f] for _, s in episodes]) for f in names}
    fmt.write_json(
        partial / fmt.STATS, {f: {k: v.tolist() for k, v in s.items()} for f, s in stats.items()}
    )
    fmt.write_json(
        partial / fmt.INFO,
        {
            "codebase_version": fmt.CODEBASE_VERSION,
            "robot_type": "franka_panda" if info.n_arms == 1 else f"franka_panda_x{info.n_arms}",
            "total_episodes": len(episodes),
            "total_frames": rows_written,
            "total_tasks": len(tasks),
            "chunks_size": fmt.CHUNKS_SIZE,
            "data_files_size_in_mb": fmt.DATA_FILE_MB,
            "video_files_size_in_mb": fmt.VIDEO_FILE_MB,
            "fps": fps,
            "splits": {"train": f"0:{len(episodes)}"},
            "data_path": fmt.DATA_PATH,
            "video_path": fmt.VIDEO_PATH,
            "features": features(info, files.video_infos),
        },
    )
    partial.rename(out)
    return {
        "out": str(out),
        "episodes": len(episodes),
        "rows": rows_written,
        "fps": fps,
        "cameras": list(info.cameras),
        "codec": codec,
        "bytes": sum(p.stat().st_size for p in out.rglob("*") if p.is_file()),
        "seconds": round(time.perf_counter() - start, 2),
    }
