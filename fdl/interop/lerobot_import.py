"""A LeRobotDataset v3.0 read into fdl's dataset layout (sim.dataset), so every stage trains on it.

    mapping = parse_map(["wrench=observation.ft[0:6]", "images.front=observation.images.cam_high"])
    summary = import_dataset("lerobot/franka_peg", "data/usb_insertion-default-64px", mapping)

A mapping names, for each SLOT fdl needs, the LeRobot feature that holds it and optionally which
values of each arm's block (`KEY=FEATURE[a:b]`; a per-arm feature holds A equal blocks, arm by arm);
unmapped slots read fdl's own export layout (lerobot_format.DEFAULT_MAP), `images.<camera>` keys
choose the cameras (default: every video feature observation.images.<camera>). A joint-torque stream
(`joint_torques=...`) replaces the wrench, converted per arm through the URDF's chain
(fdl.data.joint_torques.tcp_wrenches). A required slot the dataset lacks is an error naming the
feature and the --map key, and so is an unmapped slot whose default feature exists with other names
than fdl's (a recording's own observation.state); unmapped optional slots (OPTIONAL) that are not
there are filled as stated there and listed in the summary's "filled".

Rows are control ticks (control_hz = fps); timestamps within 1e-4 s of frame_index/fps are snapped
to it. The camera frames are the rows where observation.camera_frame_index changes (fdl's export),
else the first row at or after each k/image_hz (image_hz defaults to fps: every row a frame). fdl's
episode metadata comes from the meta/episodes columns fdl/... where present; a plain recording's
episodes are successes of seed = episode_index, variant "default", recorded with the approach guard
setting training expects.
"""

from __future__ import annotations

import difflib
import json
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from fdl.data.joint_torques import tcp_wrenches, urdf_chain
from fdl.interop import lerobot_format as fmt
from fdl.interop.video import read_frames
from sim.dataset import DatasetInfo, Episode, write_episode, write_info

SNAP_S = 1e-4  # LeRobot's timestamp tolerance
# slot -> (what it is, values per arm it may hold); a rotation is a quaternion x y z w
# (4) or a row-major matrix (9)
SLOTS: dict[str, tuple[str, tuple[int, ...]]] = {
    "tcp_pos": ("TCP position (m, arm base frame)", (3,)),
    "tcp_rot": ("TCP orientation", (4, 9)),
    "gripper": ("gripper opening in [0, 1]", (1,)),
    "q": ("joint positions (rad)", (7,)),
    "qd": ("joint velocities (rad/s)", (7,)),
    "tau": ("commanded joint torques (N*m)", (7,)),
    "wrench": ("estimated end-effector wrench [f; tau] (N, N*m, arm base frame)", (6,)),
    "joint_torques": ("external joint torques (N*m), converted to the wrench", (7,)),
    "true_wrench": ("true contact wrench (simulator only)", (6,)),
    "action_pos": ("commanded TCP position (m)", (3,)),
    "action_rot": ("commanded TCP orientation", (4, 9)),
    "action_gripper": ("commanded gripper opening", (1,)),
}
OPTIONAL = {"qd": "zeros", "tau": "zeros", "true_wrench": "the estimated wrench"}
_SOURCE = re.compile(r"^(?P<feature>[^\[\]]+?)(\[(?P<start>\d*):(?P<stop>\d*)\])?$")


@dataclass(frozen=True)
class Source:
    """Values [start:stop] of each arm's block of a LeRobot feature (stop None: to its end)."""

    feature: str
    start: int = 0
    stop: int | None = None


def parse_source(text: str) -> Source:
    """ "FEATURE" or "FEATURE[a:b]" -> Source; anything else is a ValueError showing the form."""
    match = _SOURCE.match(text.strip())
    if not match:
        raise ValueError(f"{text!r} is not FEATURE or FEATURE[a:b] (e.g. observation.state[0:3])")
    start, stop = match["start"], match["stop"]
    return Source(match["feature"], int(start) if start else 0, int(stop) if stop else None)


def parse_map(items: list[str]) -> dict[str, Source]:
    """--map KEY=FEATURE[a:b] items -> {key: Source}; keys are SLOTS or images.<camera>."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key or not value:
            raise ValueError(f"--map {item!r} is not KEY=FEATURE[a:b] (e.g. wrench=observation.ft)")
        if key not in SLOTS and not re.fullmatch(r"images\.[A-Za-z0-9_]+", key):
            close = difflib.get_close_matches(key, [*SLOTS, "images.<camera>"], n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(
                f"--map key {key!r} is unknown{hint}; keys: {sorted(SLOTS)}, images.<camera>"
            )
        out[key] = parse_source(value)
    return out


def _resolve(
    mapping: dict[str, Source], features: dict
) -> tuple[dict[str, Source], dict[str, str]]:
    """The slots to read ({slot: Source}) and the cameras ({camera: video feature}) of a dataset."""
    slots = {k: parse_source(v) for k, v in fmt.DEFAULT_MAP.items()}
    if "joint_torques" in mapping:
        slots.pop("wrench")
    slots.update({k: v for k, v in mapping.items() if k in SLOTS})
    cameras = {k.split(".", 1)[1]: v.feature for k, v in mapping.items() if k.startswith("images.")}
    if not cameras:
        cameras = {
            k[len(fmt.IMAGE_PREFIX) :]: k
            for k, ft in features.items()
            if k.startswith(fmt.IMAGE_PREFIX) and ft["dtype"] == "video"
        }
    have = sorted(features)
    for camera, feature in cameras.items():
        if features.get(feature, {}).get("dtype") != "video":
            raise ValueError(
                f"camera {camera!r}: the dataset has no video feature {feature!r} (features: "
                f"{have}); name it with --map images.{camera}=FEATURE"
            )
    if not cameras:
        raise ValueError(
            f"the dataset has no video feature {fmt.IMAGE_PREFIX}<camera> (features: {have}); fdl "
            "trains on camera frames: name each camera with --map images.<camera>=FEATURE"
        )
    for slot, source in list(slots.items()):
        mapped = slot in mapping
        feature = features.get(source.feature)
        if feature is not None and not mapped and not fmt.is_fdl_layout(source.feature, feature):
            if slot in OPTIONAL:
                slots.pop(slot)
                continue
            raise ValueError(
                f"the dataset's {source.feature!r} is not fdl's (its names: "
                f"{feature.get('names')}), so fdl's {slot} ({SLOTS[slot][0]}) is not at its "
                f"default place; name the feature that holds it: --map {slot}=FEATURE[a:b]"
            )
        if feature is None:
            if slot in OPTIONAL and not mapped:
                slots.pop(slot)
                continue
            alternative = (
                " (or the joint torques: --map joint_torques=FEATURE --urdf ROBOT.urdf "
                "--end-link LINK)"
                if slot == "wrench"
                else ""
            )
            raise ValueError(
                f"the dataset has no feature {source.feature!r} for fdl's {slot} "
                f"({SLOTS[slot][0]}); its features: {have}; name the feature that holds it: "
                f"--map {slot}=FEATURE[a:b]" + alternative
            )
    return slots, cameras


def _arms(features: dict, slots: dict[str, Source], n_arms: int | None) -> int:
    """The arm count: as given, else the number of aK. name prefixes (fdl's names), else 1."""
    if n_arms is not None:
        return n_arms
    names = features[slots["tcp_pos"].feature].get("names") or []
    prefixes = {
        m.group(1) for n in names if isinstance(n, str) and (m := re.match(r"^a(\d+)\.", n))
    }
    return max(len(prefixes), 1)


def _values(table: dict[str, np.ndarray], slot: str, source: Source, arms: int) -> np.ndarray:
    """(N, A, k) values of one slot from the rows' columns, checking the feature width and slice."""
    column = table[source.feature].reshape(len(table[source.feature]), -1)
    total = column.shape[1]
    if total % arms:
        raise ValueError(
            f"feature {source.feature!r} holds {total} values, not {arms} equal per-arm blocks; "
            "pass the right --arms"
        )
    block = column.reshape(len(column), arms, total // arms)
    values = block[..., source.start : source.stop]
    allowed = SLOTS[slot][1]
    if values.shape[-1] not in allowed:
        raise ValueError(
            f"fdl's {slot} ({SLOTS[slot][0]}) takes {' or '.join(map(str, allowed))} values per "
            f"arm; {source.feature}[{source.start}:{source.stop or ''}] gives {values.shape[-1]} "
            f"of each arm's {total // arms}: fix the slice in --map {slot}=..."
        )
    return values.astype(np.float64)


def _rotation(values: np.ndarray) -> np.ndarray:
    """(N, A, 4) quaternions x y z w or (N, A, 9) row-major matrices -> (N, A, 3, 3)."""
    if values.shape[-1] == 9:
        return values.reshape(*values.shape[:-1], 3, 3)
    return Rotation.from_quat(values.reshape(-1, 4)).as_matrix().reshape(*values.shape[:-1], 3, 3)


def _frame_rows(table: dict, times: np.ndarray, image_hz: float | None, fps: int) -> np.ndarray:
    """Indices of the rows that carry a new camera frame."""
    if image_hz is None and fmt.FRAME_INDEX in table:
        held = table[fmt.FRAME_INDEX].reshape(-1)
        return np.flatnonzero(np.r_[True, held[1:] != held[:-1]])
    rate = fps if image_hz is None else image_hz
    grid = np.arange(int(np.floor(times[-1] * rate + SNAP_S)) + 1) / rate
    return np.unique(np.searchsorted(times, grid - SNAP_S))


class _Reader:
    """The LeRobot directory: info, tasks, episodes, and the data columns of one episode."""

    def __init__(self, root: Path):
        self.root = root
        path = root / fmt.INFO
        if not path.is_file():
            raise FileNotFoundError(
                f"{root} is not a LeRobotDataset: {fmt.INFO} is missing; pass the dataset's root "
                "directory"
            )
        self.info = json.loads(path.read_text())
        version = self.info.get("codebase_version")
        if version != fmt.CODEBASE_VERSION:
            raise ValueError(
                f"{root} is a LeRobotDataset {version}, this reader reads {fmt.CODEBASE_VERSION}; "
                "convert it with LeRobot's converter "
                "(lerobot.datasets.v30.convert_dataset_v21_to_v30)"
            )
        self.fps = int(self.info["fps"])
        self.features = self.info["features"]
        pq = fmt.require("pyarrow.parquet")
        tasks = pq.read_table(root / fmt.TASKS).to_pydict()
        task_column = "task" if "task" in tasks else "__index_level_0__"
        self.tasks = dict(zip(tasks["task_index"], tasks[task_column], strict=True))
        tables = [pq.read_table(p) for p in sorted((root / "meta/episodes").glob("*/*.parquet"))]
        rows = [r for t in tables for r in t.to_pylist()]
        self.episodes = sorted(rows, key=lambda r: r["episode_index"])
        self._file, self._table = None, None

    def rows(self, episode: dict, columns: list[str]) -> dict[str, np.ndarray]:
        """The episode's rows (by frame_index), `columns` as (N, ...) arrays."""
        pq, pc = fmt.require("pyarrow.parquet"), fmt.require("pyarrow.compute")
        where = (episode["data/chunk_index"], episode["data/file_index"])
        if where != self._file:
            path = self.root / self.info["data_path"].format(
                chunk_index=where[0], file_index=where[1]
            )
            self._file, self._table = where, pq.read_table(path)
        table = self._table.filter(pc.equal(self._table["episode_index"], episode["episode_index"]))
        table = table.sort_by("frame_index")
        return {c: _numpy(table[c].combine_chunks()) for c in columns}

    def video(self, episode: dict, feature: str) -> tuple[Path, float]:
        """The video file holding `feature` of this episode and the episode's start in it (s)."""
        chunk, file = (episode[f"videos/{feature}/{k}"] for k in ("chunk_index", "file_index"))
        path = self.root / self.info["video_path"].format(
            video_key=feature, chunk_index=chunk, file_index=file
        )
        return path, float(episode[f"videos/{feature}/from_timestamp"])


def _numpy(column) -> np.ndarray:
    """A pyarrow column -> (N,) or, for list values, (N, k)."""
    if hasattr(column, "flatten"):
        return column.flatten().to_numpy(zero_copy_only=False).reshape(len(column), -1)
    return column.to_numpy(zero_copy_only=False)


def _episode(reader, record, task, slots, cameras, arms, image_hz, image_size, chain) -> Episode:
    """One episode of the LeRobot dataset as an fdl Episode filed under `task`."""
    columns = sorted(
        {s.feature for s in slots.values()} | {"timestamp", "frame_index", "task_index"}
    )
    if image_hz is None and fmt.FRAME_INDEX in reader.features:
        columns.append(fmt.FRAME_INDEX)
    table = reader.rows(record, columns)
    grid = table["frame_index"].reshape(-1) / reader.fps
    stamps = table["timestamp"].reshape(-1).astype(np.float64)
    times = np.where(np.abs(stamps - grid) < SNAP_S, grid, stamps)
    v = {s: _values(table, s, src, arms) for s, src in slots.items()}
    n = len(times)
    q = v["q"]
    wrench = tcp_wrenches(chain, q, v["joint_torques"]) if chain is not None else v["wrench"]
    frames = _frame_rows(table, times, image_hz, reader.fps)
    images = {"time": times[frames]}
    for camera, feature in cameras.items():
        path, start = reader.video(record, feature)
        images[camera] = read_frames(path, start + times[frames], image_size)
    data = {
        "images": images,
        "proprio": {
            "time": times,
            "tcp_pos": v["tcp_pos"],
            "tcp_rot": _rotation(v["tcp_rot"]),
            "gripper": v["gripper"][..., 0],
            "q": q,
            "qd": v.get("qd", np.zeros_like(q)),
            "tau": v.get("tau", np.zeros_like(q)),
        },
        "wrench": {"time": times.copy(), "estimated": wrench, "true": v.get("true_wrench", wrench)},
        "action": {
            "time": times.copy(),
            "pos": v["action_pos"],
            "rot": _rotation(v["action_rot"]),
            "gripper": v["action_gripper"][..., 0],
        },
    }
    meta = {k[4:]: val for k, val in record.items() if k.startswith("fdl/")}
    return Episode(
        task=task,
        variant=str(meta.get("variant", "default")),
        instruction=reader.tasks[int(table["task_index"][0])],
        seed=int(meta.get("seed", record["episode_index"])),
        success=bool(meta.get("success", True)),
        blind=bool(meta.get("blind", False)),
        duration_s=float(meta.get("duration_s", n / reader.fps)),
        n_arms=arms,
        params=json.loads(meta.get("params", "{}")),
        safety=json.loads(meta.get("safety", "[]")),
        data=data,
    )


def import_dataset(
    source: str | Path,
    out: str | Path,
    mapping: dict[str, Source] | None = None,
    *,
    task: str | None = None,
    image_hz: float | None = None,
    image_size: int | None = None,
    arms: int | None = None,
    urdf: str | Path | None = None,
    end_link: str | None = None,
) -> dict:
    """Read the LeRobotDataset `source` into a new fdl dataset directory `out` (written under
    OUT.partial, renamed when complete). `task` files it under that task name (default: its fdl/task
    column); `image_size` resizes every frame to S x S; `arms` overrides the arm count; `urdf` and
    `end_link` convert joint_torques to the wrench. Returns a summary: out, episodes, task, arms,
    cameras, control_hz, image_hz, filled (slot -> what stands in), seconds."""
    start, root, out = time.perf_counter(), Path(source), Path(out)
    fmt.require_extra()
    if out.exists():
        raise ValueError(f"{out} exists; choose another --out or delete it")
    mapping = mapping or {}
    if ("joint_torques" in mapping) != (urdf is not None and end_link is not None):
        raise ValueError(
            "joint torques need the robot's kinematics and the wrench's link: pass --map "
            "joint_torques=FEATURE together with --urdf ROBOT.urdf and --end-link LINK"
        )
    reader = _Reader(root)
    slots, cameras = _resolve(mapping, reader.features)
    n_arms = _arms(reader.features, slots, arms)
    chain = urdf_chain(urdf, end_link) if urdf is not None else None
    first = reader.episodes[0] if reader.episodes else {}
    task = task or first.get("fdl/task")
    if not task:
        raise ValueError(
            f"{root} does not say which fdl task its episodes are (no fdl/task column); "
            "name the task config training will use with --task (e.g. --task usb_insertion)"
        )
    partial = out.with_name(out.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    episodes = []
    for record in reader.episodes:
        episode = _episode(
            reader, record, task, slots, cameras, n_arms, image_hz, image_size, chain
        )
        write_episode(partial, episode)
        episodes.append(episode)
    if not episodes:
        raise ValueError(f"{root} has no episodes")
    if len({e.seed for e in episodes}) < len(episodes):
        raise ValueError(
            f"{root}: two episodes share one fdl/seed; fdl stores one episode per seed"
        )
    rate = float(image_hz or first.get("fdl/image_hz") or reader.fps)
    height, width = episodes[0]["images/" + next(iter(cameras))].shape[1:3]
    write_info(
        partial,
        DatasetInfo(
            task=task,
            variant=episodes[0].variant,
            instruction=episodes[0].instruction,
            n_arms=n_arms,
            cameras=tuple(cameras),
            image_height=int(height),
            image_width=int(width),
            seed=min(e.seed for e in episodes),
            keep_failed=True,
            blind=episodes[0].blind,
            time_limit_s=max(e.duration_s for e in episodes),
            control_hz=float(reader.fps),
            image_hz=rate,
            approach_guard=bool(first.get("fdl/approach_guard", True)),
        ),
    )
    partial.rename(out)
    return {
        "out": str(out),
        "episodes": len(episodes),
        "task": task,
        "arms": n_arms,
        "cameras": list(cameras),
        "control_hz": float(reader.fps),
        "image_hz": rate,
        "filled": {s: what for s, what in OPTIONAL.items() if s not in slots},
        "seconds": round(time.perf_counter() - start, 2),
    }
