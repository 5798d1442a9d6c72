"""Dataset inspection: a summary computed from the files (rates from the timestamps) and a
plot of one episode."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from sim.dataset import ARM_STREAMS, Dataset, Episode, measured_rate

CONTACT_ONSET_N = 1.0  # true contact force norm that marks the contact onset


def summarize(dataset: Dataset) -> dict:
    """Header facts plus what the episode files hold: durations, success and measured
    rates per stream."""
    info = dataset.info
    episodes = [dataset.load(i, images=False) for i in range(len(dataset))]
    durations = np.array([e.duration_s for e in episodes])
    rates = {
        g: [measured_rate(e.data[g]["time"]) for e in episodes] for g in ("images", *ARM_STREAMS)
    }
    keys = None  # path -> shape in the first episode
    if episodes:
        first = episodes[0]
        keys = {
            f"{g}/{k}": list(v.shape) for g, arrays in first.data.items() for k, v in arrays.items()
        }
        n_frames = len(first.data["images"]["time"])
        keys.update(
            {
                f"images/{c}": [n_frames, info.image_height, info.image_width, 3]
                for c in info.cameras
            }
        )
    return {
        "path": str(dataset.path),
        "task": info.task,
        "variant": info.variant,
        "instruction": info.instruction,
        "blind": info.blind,
        "keep_failed": info.keep_failed,
        "episodes": len(episodes),
        "successful": sum(e.success for e in episodes),
        "failed_seeds": len(info.failed_seeds),
        "seeds": dataset.seeds,
        "duration_s": _stats(durations),
        "declared_hz": {"images": info.image_hz, **{g: info.control_hz for g in ARM_STREAMS}},
        "measured_hz": {g: _stats(np.array(r)) for g, r in rates.items()},
        "cameras": list(info.cameras),
        "image_shape": [info.image_height, info.image_width, 3],
        "keys": keys,
        "size_mb": round(sum(p.stat().st_size for p in dataset.episodes) / 2**20, 2),
    }


def _stats(values: np.ndarray) -> dict[str, float] | None:
    if not len(values):
        return None
    return {
        "min": round(float(values.min()), 3),
        "mean": round(float(values.mean()), 3),
        "max": round(float(values.max()), 3),
    }


def format_summary(s: dict) -> str:
    """The summary as readable lines."""

    def span(stats):
        return (
            "-"
            if stats is None
            else f"{stats['mean']:.2f} (min {stats['min']:.2f}, max {stats['max']:.2f})"
        )

    seeds = f"{s['seeds'][0]}..{s['seeds'][-1]}" if s["seeds"] else "-"
    lines = [
        f"dataset    {s['path']}",
        f"task       {s['task']} ({s['variant']}): {s['instruction']!r}"
        + (" [blind expert]" if s["blind"] else ""),
        f"episodes   {s['episodes']} ({s['successful']} successful), seeds {seeds}, "
        f"{s['failed_seeds']} failed seeds not stored, {s['size_mb']} MB",
        f"duration   {span(s['duration_s'])} s",
        f"cameras    {', '.join(s['cameras'])}, images "
        f"{'x'.join(map(str, s['image_shape']))} uint8",
        "rates      measured from the timestamps, mean over episodes",
        *(
            f"  {g:<20} {span(m)} Hz (declared {s['declared_hz'][g]})"
            for g, m in s["measured_hz"].items()
        ),
        "keys       "
        + ("-" if s["keys"] is None else f"(shapes in episode of seed {s['seeds'][0]})"),
    ]
    lines += [f"  {k:<20} {tuple(v)}" for k, v in (s["keys"] or {}).items()]
    return "\n".join(lines)


def contact_onset(episode: Episode, threshold: float = CONTACT_ONSET_N) -> float | None:
    """First time (s) the true contact force norm of any arm exceeds `threshold`;
    None without contact."""
    force = np.linalg.norm(episode["wrench/true"][..., :3], axis=-1).max(axis=1)
    above = np.flatnonzero(force > threshold)
    return float(episode["wrench/time"][above[0]]) if len(above) else None


def check_episode(dataset: Dataset, index: int) -> int:
    """`index` if it is an episode position of the dataset (0 .. len - 1, seed order), else
    ValueError with the range."""
    if not len(dataset):
        raise ValueError(f"dataset {dataset.path} has no episodes: there is no episode {index}")
    if not 0 <= index < len(dataset):
        raise ValueError(
            f"episode {index} is out of range: dataset {dataset.path} has {len(dataset)} episodes, "
            f"valid --episode values are 0..{len(dataset) - 1}"
        )
    return index


def check_plot_path(out: str | Path) -> Path:
    """`out` as a Path if a PNG can be written there: its directory must already exist (no
    directory is created)."""
    out = Path(out)
    if out.is_dir():
        raise ValueError(f"{out} is a directory: pass the path of the PNG file to write")
    parent = out.parent
    if not parent.is_dir():
        what = "is not a directory" if parent.exists() else "does not exist: create it first"
        raise FileNotFoundError(
            f"directory {parent} {what} (the plot's directory is never created)"
        )
    return out


def plot_episode(episode: Episode, out: str | Path, n_frames: int = 6) -> Path:
    """PNG: estimated (solid) and true (dashed) force components per arm with the contact onset
    marked, above a strip of `n_frames` evenly spaced frames of each camera. The directory of `out`
    must exist (check_plot_path): nothing but the file is created."""
    out = check_plot_path(out)
    cameras, n_arms = episode.cameras, episode.n_arms
    fig = Figure(figsize=(2.0 * n_frames, 3.0 * n_arms + 2.0 * len(cameras)), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(
        n_arms + len(cameras), 1, height_ratios=[3.0] * n_arms + [2.0] * len(cameras)
    )
    t, onset = episode["wrench/time"], contact_onset(episode)
    for a in range(n_arms):
        ax = fig.add_subplot(grid[a])
        for c, (axis, color) in enumerate(
            zip("xyz", ("tab:red", "tab:green", "tab:blue"), strict=True)
        ):
            ax.plot(
                t,
                episode["wrench/true"][:, a, c],
                color=color,
                lw=1.6,
                ls="--",
                alpha=0.6,
                label=f"f{axis} true",
            )
            ax.plot(
                t,
                episode["wrench/estimated"][:, a, c],
                color=color,
                lw=0.8,
                label=f"f{axis} estimated",
            )
        if onset is not None:
            ax.axvline(onset, color="k", lw=0.8, ls=":", label=f"contact onset {onset:.2f} s")
        ax.set(
            xlabel="time (s)",
            ylabel="force on the end effector (N)",
            title=(
                f"{episode.task} seed {episode.seed} arm {a}: "
                f"{'success' if episode.success else 'failure'}"
            ),
        )
        ax.legend(fontsize=7, ncol=4, loc="upper left")
    frame_time = episode["images/time"]
    picks = np.linspace(0, len(frame_time) - 1, min(n_frames, len(frame_time))).round().astype(int)
    for row, cam in enumerate(cameras):
        strip = grid[n_arms + row].subgridspec(1, n_frames)
        for col, k in enumerate(picks):
            ax = fig.add_subplot(strip[col])
            ax.imshow(episode.data["images"][cam][k])
            ax.set_title(f"{cam} {frame_time[k]:.2f} s", fontsize=8)
            ax.set_axis_off()
    fig.savefig(out, dpi=100)
    return out
