"""The demonstration dataset format (its one definition) with its writer and reader.

A dataset is a DIRECTORY:

    dataset.json            the header, rewritten atomically (temp file + os.replace)
    episode_<seed:06d>.h5   one HDF5 file per kept episode, e.g. episode_000042.h5
    episode_<seed:06d>.h5.partial
                            an episode being written; renamed into place (os.replace) only when
                            complete, so a kill never leaves half an episode under the final name.
                            Leftovers are stale and removed by the next `fdl collect`.

dataset.json keys:
    format "fdl-demos", format_version 1, task, variant, instruction, n_arms,
    control_hz (100: proprio, wrench and action streams), image_hz (30),
    cameras (names in model order, e.g. ["external", "a0_wrist"]), image_height, image_width,
    seed (the base seed: episodes are seeds seed, seed+1, ...), keep_failed (failed episodes are
    stored too), blind (the expert ran without force feedback), time_limit_s (episode limit used),
    approach_guard (the controller's approach guard was on; a header written before the key existed
    reads false: those datasets were collected without it),
    failed_seeds (seeds attempted whose failed episode was not stored, so a resumed run skips them).

Episode file, attributes:
    task, variant, instruction, seed, success (bool), blind (bool), duration_s, n_arms,
    params (JSON of EpisodeParams.flat(), hidden values included), safety (JSON of
    env.safety_report()), format_version.
Episode file, datasets. Times are float64 seconds from the episode start; A is the arm axis:
    images/time (Nf,)            images/<camera> (Nf, H, W, 3) uint8, one chunk per frame, lzf
    proprio/time (Nc,)           proprio/tcp_pos (Nc, A, 3), tcp_rot (Nc, A, 3, 3), gripper (Nc, A),
                                 q (Nc, A, 7), qd (Nc, A, 7), tau (Nc, A, 7)
    wrench/time (Nc,)            wrench/estimated (Nc, A, 6), wrench/true (Nc, A, 6)
    action/time (Nc,)            action/pos (Nc, A, 3), action/rot (Nc, A, 3, 3),
                                 action/gripper (Nc, A)
Row i of proprio and wrench is the observation at time[i]; row i of action is the command issued
at time[i] from that observation. Images are the frames rendered on the env's frame ticks. Wrenches
are [force; torque] on the end effector in the arm base frame (estimated from joint torques, and the
simulator's contact truth). Readers use the timestamps, never an assumed rate.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from sim.panda import N_JOINTS

FORMAT = "fdl-demos"
FORMAT_VERSION = 1
HEADER = "dataset.json"
PARTIAL_SUFFIX = ".partial"
RATE_TOLERANCE = 0.05  # relative deviation of a measured stream rate from the declared one

# group -> key -> per-arm trailing shape; every array is (N, A, *shape) with N = len(group/time).
ARM_STREAMS: dict[str, dict[str, tuple[int, ...]]] = {
    "proprio": {
        "tcp_pos": (3,),
        "tcp_rot": (3, 3),
        "gripper": (),
        "q": (N_JOINTS,),
        "qd": (N_JOINTS,),
        "tau": (N_JOINTS,),
    },
    "wrench": {"estimated": (6,), "true": (6,)},
    "action": {"pos": (3,), "rot": (3, 3), "gripper": ()},
}
ATTRS = (
    "task",
    "variant",
    "instruction",
    "seed",
    "success",
    "blind",
    "duration_s",
    "n_arms",
    "params",
    "safety",
    "format_version",
)
_EPISODE_NAME = re.compile(r"^episode_(\d{6,})\.h5$")


def required_keys(cameras: tuple[str, ...]) -> tuple[str, ...]:
    """Every dataset path an episode file must hold, e.g. "proprio/tcp_pos", "images/external"."""
    keys = ["images/time", *(f"images/{c}" for c in cameras)]
    for group, streams in ARM_STREAMS.items():
        keys += [f"{group}/time", *(f"{group}/{k}" for k in streams)]
    return tuple(keys)


def episode_path(directory: str | Path, seed: int) -> Path:
    return Path(directory) / f"episode_{seed:06d}.h5"


def _partial(path: Path) -> Path:
    return path.with_name(path.name + PARTIAL_SUFFIX)


# ----------------------------------------------------------------------------------------- header


@dataclass
class DatasetInfo:
    """The contents of dataset.json. Every field but `failed_seeds` is the dataset's identity."""

    task: str
    variant: str
    instruction: str
    n_arms: int
    cameras: tuple[str, ...]
    image_height: int
    image_width: int
    seed: int
    keep_failed: bool
    blind: bool
    time_limit_s: float
    control_hz: float
    image_hz: float
    approach_guard: bool
    failed_seeds: list[int] = field(default_factory=list)
    format: str = FORMAT
    format_version: int = FORMAT_VERSION

    def to_json(self) -> dict:
        return {**dataclasses.asdict(self), "cameras": list(self.cameras)}

    def mismatches(self, other: DatasetInfo) -> list[str]:
        """Identity fields that differ, as "name: self value != other value"."""
        return [
            f"{f.name}: {getattr(self, f.name)!r} != {getattr(other, f.name)!r}"
            for f in dataclasses.fields(self)
            if f.name != "failed_seeds" and getattr(self, f.name) != getattr(other, f.name)
        ]


def read_info(directory: str | Path) -> DatasetInfo:
    """Read and validate `directory`/dataset.json; every problem is a ValueError naming its fix."""
    directory = Path(directory)
    if not directory.exists():
        raise FileNotFoundError(
            f"dataset {directory} does not exist; create it with `fdl collect --out {directory}`"
        )
    if not directory.is_dir():
        raise ValueError(
            f"{directory} is a file; a dataset is a directory holding {HEADER} (pass that "
            "directory)"
        )
    path = directory / HEADER
    if not path.is_file():
        raise ValueError(
            f"{directory} is not an fdl dataset: {HEADER} is missing; "
            f"collect one with `fdl collect --out {directory}` or pass the dataset's directory"
        )
    try:
        raw = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(
            f"{path} is corrupt ({err}); delete the directory and collect again"
        ) from None
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        found = raw.get("format") if isinstance(raw, dict) else type(raw).__name__
        raise ValueError(
            f"{path} is not an {FORMAT} header (format {found!r}); pass a directory made by "
            "`fdl collect`"
        )
    if raw.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{path} has format_version {raw.get('format_version')!r}, this reader reads "
            f"{FORMAT_VERSION}; collect the data again with this version of `fdl collect`"
        )
    # headers from before the guard existed: collected without it
    raw.setdefault("approach_guard", False)
    names = {f.name for f in dataclasses.fields(DatasetInfo)}
    missing, unknown = sorted(names - set(raw)), sorted(set(raw) - names)
    if missing or unknown:
        raise ValueError(
            f"{path} is corrupt: missing keys {missing}, unknown keys {unknown}; "
            "delete the directory and collect again"
        )
    return DatasetInfo(
        **{**raw, "cameras": tuple(raw["cameras"]), "failed_seeds": list(raw["failed_seeds"])}
    )


def write_info(directory: str | Path, info: DatasetInfo) -> None:
    """Write dataset.json atomically."""
    path = Path(directory) / HEADER
    tmp = _partial(path)
    tmp.write_text(json.dumps(info.to_json(), indent=2) + "\n")
    os.replace(tmp, path)


# --------------------------------------------------------------------------------------- episodes


@dataclass
class Episode:
    """One episode in memory: the attributes and `data[group][key]` arrays of the
    file layout above."""

    task: str
    variant: str
    instruction: str
    seed: int
    success: bool
    blind: bool
    duration_s: float
    n_arms: int
    params: dict[str, float]
    safety: list[dict[str, int]]
    data: dict[str, dict[str, np.ndarray]]

    def __getitem__(self, key: str) -> np.ndarray:
        """`episode["proprio/tcp_pos"]`."""
        group, name = key.split("/", 1)
        return self.data[group][name]

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(k for k in self.data.get("images", {}) if k != "time")

    def check(self) -> None:
        """Raise ValueError unless every stream has the layout's keys, dtypes and
        consistent shapes."""
        images = self.data.get("images", {})
        if "time" not in images:
            problems = ["images/time is missing"]
        else:
            problems = [
                p
                for cam in self.cameras
                if (
                    p := _frames_problem(
                        cam, images[cam].shape, images[cam].dtype, len(images["time"])
                    )
                )
            ]
        for group, streams in ARM_STREAMS.items():
            arrays = self.data.get(group, {})
            if "time" not in arrays:
                problems.append(f"{group}/time is missing")
                continue
            n = len(arrays["time"])
            for key, shape in streams.items():
                expected = (n, self.n_arms, *shape)
                if key not in arrays:
                    problems.append(f"{group}/{key} is missing")
                elif arrays[key].shape != expected:
                    problems.append(
                        f"{group}/{key} has shape {arrays[key].shape}, expected {expected}"
                    )
        if problems:
            raise ValueError(f"episode {self.seed} is inconsistent: " + "; ".join(problems))

    def nonfinite(self) -> list[str]:
        """One line per numeric stream holding NaN or inf, e.g. "action/pos has 2 non-finite
        values (NaN/inf)"."""
        return [
            f"{group}/{key} has {n} non-finite value{'s' if n > 1 else ''} (NaN/inf)"
            for group, key in [("images", "time")]
            + [(g, k) for g in ARM_STREAMS for k in ("time", *ARM_STREAMS[g])]
            if (
                n := int(
                    np.size(self[f"{group}/{key}"]) - np.isfinite(self[f"{group}/{key}"]).sum()
                )
            )
        ]


def _frames_problem(
    camera: str, shape: tuple, dtype, n_frames: int, size: tuple[int, int] | None = None
) -> str:
    """Why frames of `shape`/`dtype` are not (n_frames, H, W, 3) uint8 (with (H, W) = size
    if given), or ""."""
    ok = dtype == np.uint8 and len(shape) == 4 and shape[0] == n_frames and shape[3] == 3
    if ok and (size is None or tuple(shape[1:3]) == tuple(size)):
        return ""
    hw = "H, W" if size is None else f"{size[0]}, {size[1]}"
    return f"images/{camera} is {dtype} {tuple(shape)}, expected uint8 ({n_frames}, {hw}, 3)"


# bytes kept free beyond an episode's arrays (HDF5 metadata, other writers)
DISK_MARGIN = 64 * 1024 * 1024


class DiskFullError(ValueError):
    """The dataset's disk cannot take the next episode."""


def write_episode(directory: str | Path, episode: Episode, *, commit: bool = True) -> Path:
    """Write `episode` to <directory>/episode_<seed>.h5 atomically and return that path.

    The file is written under a `.partial` name first; with commit=False it is left there for
    `commit_episode` (collection commits in seed order), otherwise it is renamed into place. A disk
    without room for the episode's arrays (uncompressed, plus DISK_MARGIN) is a DiskFullError before
    anything is written (HDF5 may crash when a write runs out of space), and any failed write
    removes the partial file.
    """
    episode.check()
    final = episode_path(directory, episode.seed)
    tmp = _partial(final)
    needed = (
        sum(np.asarray(v).nbytes for arrays in episode.data.values() for v in arrays.values())
        + DISK_MARGIN
    )
    free = shutil.disk_usage(Path(directory)).free
    if free < needed:
        raise DiskFullError(
            f"{directory} has {free / 1e6:.0f} MB free, an episode needs up to {needed / 1e6:.0f} "
            "MB: free space (or choose another --out) and rerun the same command, which resumes"
        )
    try:
        _write_h5(tmp, episode)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise DiskFullError(
            f"writing {tmp.name} into {directory} failed ({err}); nothing of that episode was "
            "kept: free space (or choose another --out) and rerun the same command, which resumes"
        ) from None
    if commit:
        return commit_episode(directory, episode.seed)
    return tmp


def _write_h5(tmp: Path, episode: Episode) -> None:
    with h5py.File(tmp, "w") as f:
        for key in (
            "task",
            "variant",
            "instruction",
            "seed",
            "success",
            "blind",
            "duration_s",
            "n_arms",
        ):
            f.attrs[key] = getattr(episode, key)
        f.attrs["params"] = json.dumps(episode.params)
        f.attrs["safety"] = json.dumps(episode.safety)
        f.attrs["format_version"] = FORMAT_VERSION
        for group, arrays in episode.data.items():
            for key, value in arrays.items():
                if group == "images" and key != "time":
                    f.create_dataset(
                        f"{group}/{key}",
                        data=value,
                        chunks=(1, *value.shape[1:]),
                        compression="lzf",
                    )
                else:
                    f.create_dataset(f"{group}/{key}", data=np.asarray(value, np.float64))


def commit_episode(directory: str | Path, seed: int) -> Path:
    """Rename a complete `.partial` episode file into place."""
    final = episode_path(directory, seed)
    os.replace(_partial(final), final)
    return final


def remove_partials(directory: str | Path) -> list[Path]:
    """Delete leftover `.partial` files (interrupted writes); returns what was removed."""
    stale = sorted(Path(directory).glob(f"*{PARTIAL_SUFFIX}"))
    for path in stale:
        path.unlink()
    return stale


def read_episode(
    path: str | Path, cameras: tuple[str, ...], image_size: tuple[int, int], *, images: bool = True
) -> Episode:
    """Read one episode file, checking its version, attributes, keys and shapes (`images=False`
    skips the frames)."""
    path = Path(path)
    fix = f"delete {path.name} and rerun the same `fdl collect` command to record it again"
    try:
        f = h5py.File(path, "r")
    except FileNotFoundError:
        raise
    except OSError as err:
        raise ValueError(f"{path} is not a readable HDF5 episode ({err}); {fix}") from None
    with f:
        missing = [k for k in ATTRS if k not in f.attrs] + [
            k for k in required_keys(cameras) if k not in f
        ]
        if missing:
            raise ValueError(f"{path} lacks {missing}; {fix}")
        if int(f.attrs["format_version"]) != FORMAT_VERSION:
            raise ValueError(
                f"{path} has format_version {f.attrs['format_version']}, this reader reads "
                f"{FORMAT_VERSION}; {fix}"
            )
        a = f.attrs
        data = {"images": {"time": f["images/time"][()]}}
        n_frames = len(data["images"]["time"])
        bad = [
            p
            for c in cameras
            if (
                p := _frames_problem(
                    c, f[f"images/{c}"].shape, f[f"images/{c}"].dtype, n_frames, image_size
                )
            )
        ]
        if bad:
            raise ValueError(f"{path}: {'; '.join(bad)}; {fix}")
        if images:
            data["images"].update({c: f[f"images/{c}"][()] for c in cameras})
        for group, streams in ARM_STREAMS.items():
            data[group] = {k: f[f"{group}/{k}"][()] for k in ("time", *streams)}
        episode = Episode(
            task=str(a["task"]),
            variant=str(a["variant"]),
            instruction=str(a["instruction"]),
            seed=int(a["seed"]),
            success=bool(a["success"]),
            blind=bool(a["blind"]),
            duration_s=float(a["duration_s"]),
            n_arms=int(a["n_arms"]),
            params=json.loads(a["params"]),
            safety=json.loads(a["safety"]),
            data=data,
        )
    try:
        episode.check()
    except ValueError as err:
        raise ValueError(f"{path}: {err}; {fix}") from None
    return episode


# ----------------------------------------------------------------------------------------- reader


@dataclass(frozen=True)
class Expected:
    """What a consumer requires of a dataset; None accepts what the header declares."""

    task: str | None = None
    variant: str | None = None
    n_arms: int | None = None
    control_hz: float | None = None
    image_hz: float | None = None
    cameras: tuple[str, ...] | None = None
    image_size: tuple[int, int] | None = None  # (height, width)
    approach_guard: bool | None = None  # the controller's approach guard during collection
    keys: tuple[str, ...] = ()  # dataset paths the consumer reads, e.g. ("wrench/estimated",)


def measured_rate(times: np.ndarray) -> float:
    """Mean sample rate (Hz) from timestamps; nan with fewer than two samples."""
    times = np.asarray(times, float)
    return (
        float((len(times) - 1) / (times[-1] - times[0]))
        if len(times) > 1 and times[-1] > times[0]
        else float("nan")
    )


class Dataset:
    """A dataset directory. `Dataset(path).load(0)` -> the first Episode in seed order."""

    def __init__(self, path: str | Path, task: str | None = None):
        self.path = Path(path)
        self.info = read_info(self.path)
        if task is not None and task != self.info.task:
            raise ValueError(
                f"dataset {self.path} holds task {self.info.task!r}, not {task!r}; "
                f"pass a dataset of {task!r} or collect one with `fdl collect --task {task}`"
            )
        found = [
            (int(m.group(1)), p) for p in self.path.iterdir() if (m := _EPISODE_NAME.match(p.name))
        ]
        self.episodes: list[Path] = [p for _, p in sorted(found)]
        self.seeds: list[int] = [s for s, _ in sorted(found)]

    def __len__(self) -> int:
        return len(self.episodes)

    def load(
        self, index: int | None = None, *, seed: int | None = None, images: bool = True
    ) -> Episode:
        """The episode at position `index` in seed order, or the one recorded with `seed`."""
        if (index is None) == (seed is None):
            raise ValueError("pass exactly one of index or seed")
        if seed is not None:
            if seed not in self.seeds:
                raise ValueError(
                    f"dataset {self.path} has no episode with seed {seed}; seeds: {self.seeds}"
                )
            index = self.seeds.index(seed)
        if not -len(self) <= index < len(self):
            raise ValueError(
                f"episode index {index} is out of range: dataset {self.path} has "
                f"{len(self)} episodes"
            )
        info = self.info
        episode = read_episode(
            self.episodes[index], info.cameras, (info.image_height, info.image_width), images=images
        )
        self._check_attrs(episode, self.episodes[index])
        return episode

    def _check_attrs(self, episode: Episode, path: Path) -> None:
        info = self.info
        wrong = [
            f"{k}={getattr(episode, k)!r} (header {getattr(info, k)!r})"
            for k in ("task", "variant", "n_arms", "blind")
            if getattr(episode, k) != getattr(info, k)
        ]
        if episode.seed != self.seeds[self.episodes.index(path)]:
            wrong.append(f"seed={episode.seed} (file name {path.name})")
        if wrong:
            raise ValueError(
                f"{path} does not belong to dataset {self.path}: {', '.join(wrong)}; "
                "remove the file or collect into a separate directory"
            )

    def validate(self, expected: Expected | None = None) -> None:
        """Check the header and every episode against the header and `expected`;
        ValueError lists all problems.

        Checks declared task/variant/arms/rates/cameras/image size/approach guard, the episodes'
        keys, shapes, that every numeric stream is finite, and the stream rates measured from their
        timestamps (within 5% of the declared rates).
        """
        expected = expected or Expected()
        info, problems = self.info, []
        declared = {
            "task": info.task,
            "variant": info.variant,
            "n_arms": info.n_arms,
            "control_hz": info.control_hz,
            "image_hz": info.image_hz,
            "cameras": info.cameras,
            "image_size": (info.image_height, info.image_width),
            "approach_guard": info.approach_guard,
        }
        for name, value in declared.items():
            want = getattr(expected, name)
            if (
                want is not None
                and (tuple(want) if isinstance(want, (tuple, list)) else want) != value
            ):
                problems.append(f"{name} is {value!r}, required {want!r}")
        if not self.episodes:
            problems.append("it has no episodes")
        known = set(required_keys(info.cameras))
        unknown = [k for k in expected.keys if k not in known]
        if unknown:
            problems.append(
                f"required keys {unknown} are not part of this dataset (it has {sorted(known)})"
            )
        rates = {"images": info.image_hz, **{g: info.control_hz for g in ARM_STREAMS}}
        bad: list[
            str
        ] = []  # episode files with a problem of their own: re-recording them repairs the dataset
        for index, path in enumerate(self.episodes):
            try:
                # frame shapes are checked from the file's metadata
                episode = self.load(index, images=False)
            except ValueError as err:
                problems.append(str(err))
                continue
            found = [f"{path.name}: {p}" for p in episode.nonfinite()]
            for group, rate in rates.items():
                got = measured_rate(episode.data[group]["time"])
                if not abs(got - rate) <= RATE_TOLERANCE * rate:
                    found.append(
                        f"{path.name}: {group} measured at {got:.2f} Hz, declared {rate} Hz"
                    )
            problems += found
            bad += [path.name] if found else []
        if problems:
            fix = (
                f"delete {', '.join(bad)} and rerun the same `fdl collect` command to record "
                f"{'it' if len(bad) == 1 else 'them'} again"
                if bad and len(bad) == len(problems)
                else "collect a dataset with the required settings (`fdl collect`)"
            )
            raise ValueError(
                f"dataset {self.path} does not match what is required: "
                + "; ".join(problems)
                + "; "
                + fix
            )
