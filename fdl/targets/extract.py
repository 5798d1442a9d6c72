"""Offline extraction of paired correction targets with the frozen teacher, cached on disk.

Per episode: sample the schedule (fdl.data.schedule), encode one prefix E_k per reference query,
sample A_k^ref = T(E_k, S_k, None, eps_k, agnostic); then for every correction time t with its
selected query k, sample cond_{t|k} and ref_{t|k} as ONE batch from the shared E_k and eps_k
(TemporalTeacher.sample_pair), and form the targets (fdl.targets.paired). With
`targets.reference = zero_wrench` a measured-zero wrench history (0 N and 0 N*m normalized like any
reading, mask True: fdl.conventions.normalizer.measured_zero_history) replaces the agnostic mode for
A_k^ref and ref_{t|k} alike (the zero_wrench_query ablation); with `conditioned` A_k^ref is the
teacher conditioned on the wrench history at t_k (the chunk the Temporal Teacher executes: the
a2c2 method's base).

Cache: runs/targets/<key>/ with one shard per episode (`episode_<seed>.pt`, written atomically,
so an interrupted extraction resumes) and `targets.json` (the key's contents and the ceiling
report). The key hashes the teacher checkpoint's bytes, the schedule and target settings, the data
selection and TARGETS_FORMAT (the version of the extraction's semantics), so any change extracts
anew and an unchanged config reuses the cache.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from fdl.config.schema import ScheduleConfig
from fdl.conventions.normalizer import measured_zero_history
from fdl.conventions.timing import interpolate_chunk
from fdl.data.schedule import sample_schedule, schedule_spec
from fdl.data.windows import (
    EpisodeWindows,
    contact_force_at,
    demonstrated_chunks,
    states_at,
    wrench_histories,
)
from fdl.digests import verify, write_digest
from fdl.models.temporal_teacher import TemporalTeacher
from fdl.runs import write_json_atomic
from fdl.targets.paired import alignment, delay_target, force_target, pose

CONTACT_BINS_N = (1.0, 3.0, 5.0, 7.0)  # free space below 1 N
AGE_BINS_S = (0.1, 0.2, 0.3, 0.4)
# Bumped whenever the same settings would extract different targets. 2: the zero-wrench query is a
# measured 0 N (normalize_wrenches(0)), not the normalized 0 of format 1 (the training-mean wrench).
TARGETS_FORMAT = 2


def cache_key(cfg: DictConfig, teacher_ckpt: Path) -> tuple[str, dict]:
    digest = hashlib.sha256(teacher_ckpt.read_bytes()).hexdigest()
    spec = {
        "format": TARGETS_FORMAT,
        "teacher": digest,
        "schedule": schedule_spec(OmegaConf.to_container(cfg.schedule)),
        # Every target kind is extracted at once, so the choice of force target
        # does not key the cache.
        "targets": {
            k: v
            for k, v in OmegaConf.to_container(cfg.targets).items()
            if k not in ("batch_size", "force_target")
        },
        "data": {
            k: cfg.data[k]
            for k in (
                "episodes",
                "collect_seed",
                "val_fraction",
                "split_seed",
                "image_size",
                "force_history_s",
            )
        },
        "task": OmegaConf.to_container(cfg.task),
        "K": cfg.student.K,
    }
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16], spec


@torch.no_grad()
def extract_episode(
    teacher: TemporalTeacher, episode, windows: EpisodeWindows, cfg: DictConfig
) -> dict:
    """All correction samples of one episode (M of them, Q reference queries) as a dict of tensors.

    Student inputs: query (M,) index into query_prefix (Q, N, d)/query_mask (Q, N); state (M, 10A),
    force (M, T, 6A), force_mask (M, T), reference = P(A_k^ref(t_j)) (M, K, 9A), timing (M, 2).
    Targets (M, K, 9A): force_target, delay_target, full_target = P(cond) + Gamma, demo_force_target
    (with demo_mask (M, K)); also cond = P(cond), gamma, and metadata time,
    query_time, contact_force.
    """
    d, norm, n_arms = cfg.data, teacher.normalizer, teacher.n_arms
    k_steps, horizon, pose_index = cfg.student.K, teacher.horizon, teacher.pose_index
    zero_ref = cfg.targets.reference == "zero_wrench"
    end = float(episode["action/time"][-1])
    sched = sample_schedule(
        windows.time,
        end,
        ScheduleConfig.from_mapping(cfg.schedule),
        seed=(cfg.targets.schedule_seed, episode.seed),
        image_hz=d.image_hz,
    )
    if len(sched) == 0:
        raise ValueError(
            f"episode {episode.seed} is too short for its first reference query to become ready"
        )

    # Query level: one prefix, state and noise per reference query k.
    n_q = sched.n_queries
    tokens, token_mask = teacher.encode_instructions([episode.instruction] * n_q)
    prefix = teacher.encode_prefix(
        torch.from_numpy(windows.images[sched.query_frame]), tokens, token_mask
    )
    pos_k, rot_k, _, state_k = states_at(episode, sched.query_time)
    state_k = norm.normalize_states(torch.from_numpy(state_k))
    eps = torch.stack([sched.noise(k, (horizon, teacher.action_dim)) for k in range(n_q)])
    history_len = wrench_histories(episode, windows.time[:1], d.force_history_s, d.control_hz)[
        0
    ].shape[1]
    if zero_ref:
        a_ref = teacher.sample(
            prefix, state_k, measured_zero_history(norm, n_q, history_len), eps, "conditioned"
        )
    elif (
        cfg.targets.reference == "conditioned"
    ):  # the chunk a directly executed teacher runs: on F_k at t_k
        raw_k, mask_k = wrench_histories(episode, sched.query_time, d.force_history_s, d.control_hz)
        mask_k = torch.from_numpy(mask_k)
        history_k = (norm.normalize_wrench_history(torch.from_numpy(raw_k), mask_k), mask_k)
        a_ref = teacher.sample(prefix, state_k, history_k, eps, "conditioned")
    else:
        a_ref = teacher.sample(prefix, state_k, None, eps, "agnostic")

    # Correction level: cond and ref at (S_t, F_t) from E_k and eps_k, batched.
    t, k = sched.correction_time, torch.from_numpy(sched.selected_query)
    pos_t, rot_t, _, state_t = states_at(episode, t)
    force_raw, force_mask = wrench_histories(episode, t, d.force_history_s, d.control_hz)
    force_mask = torch.from_numpy(force_mask)
    force = norm.normalize_wrench_history(torch.from_numpy(force_raw), force_mask)
    state_t_n = norm.normalize_states(torch.from_numpy(state_t))
    cond, ref = [], []
    for chunk in torch.arange(len(t)).split(cfg.targets.batch_size):
        kc = k[chunk]
        reference_history = (
            measured_zero_history(norm, len(chunk), history_len) if zero_ref else None
        )
        c, r = teacher.sample_pair(
            prefix.take(kc),
            state_t_n[chunk],
            (force[chunk], force_mask[chunk]),
            eps[kc],
            reference_history=reference_history,
        )
        cond.append(c[:, :k_steps])
        ref.append(r[:, :k_steps])
    cond, ref = torch.cat(cond), torch.cat(ref)

    step_times = torch.from_numpy(sched.step_times(k_steps))
    t_k = torch.from_numpy(sched.query_time)[k]
    ref_interp = interpolate_chunk(a_ref[k].double(), t_k, step_times, d.image_hz).float()
    state_pair = (torch.from_numpy(pos_t), torch.from_numpy(rot_t))
    state_ref = (torch.from_numpy(pos_k)[k], torch.from_numpy(rot_k)[k])
    gamma = alignment(ref, norm, n_arms, pose_index, state_pair, state_ref)
    demo, demo_mask = demonstrated_chunks(episode, t, pos_t, rot_t, k_steps, d.image_hz)
    demo = norm.normalize_actions(torch.from_numpy(demo))
    return {
        "query_prefix": prefix.tokens,
        "query_mask": prefix.mask,
        "query_time": torch.from_numpy(sched.query_time),
        "query": k,
        "time": torch.from_numpy(t),
        "state": state_t_n,
        "force": force,
        "force_mask": force_mask,
        "reference": pose(ref_interp, pose_index),
        "timing": torch.from_numpy(sched.timing_features()).float(),
        "force_target": force_target(cond, ref, pose_index),
        "delay_target": delay_target(ref, ref_interp, gamma, pose_index),
        "full_target": pose(cond, pose_index) + gamma,
        "demo_force_target": force_target(demo, ref, pose_index),
        "demo_mask": torch.from_numpy(demo_mask),
        "cond": pose(cond, pose_index),
        "gamma": gamma,
        "contact_force": torch.from_numpy(contact_force_at(episode, t)),
        "schedule": {name: torch.as_tensor(v) for name, v in sched.to_dict().items()},
    }


def _save_atomic(path: Path, payload: dict) -> None:
    """The shard written to a temporary name, renamed, then its digest beside it (fdl.digests)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    os.close(fd)
    torch.save(payload, tmp)
    os.replace(tmp, path)
    write_digest(path)


def ensure_targets(
    cfg: DictConfig,
    teacher: TemporalTeacher,
    teacher_ckpt: Path,
    episodes: dict[int, object],
    windows: dict[int, EpisodeWindows],
    progress: bool = True,
) -> Path:
    """Extract (or reuse, or resume) the targets of these episodes; returns the cache directory."""
    key, spec = cache_key(cfg, teacher_ckpt)
    out = Path(cfg.run.root) / "targets" / key
    out.mkdir(parents=True, exist_ok=True)
    teacher.eval()
    from tqdm import tqdm

    with _extraction_lock(out):
        todo = [i for i in episodes if not (out / f"episode_{episodes[i].seed:06d}.pt").is_file()]
        for i in tqdm(todo, desc="targets", disable=not progress or not todo, unit="episode"):
            shard = extract_episode(teacher, episodes[i], windows[i], cfg)
            _save_atomic(out / f"episode_{episodes[i].seed:06d}.pt", shard)
        if not (out / "targets.json").is_file() or todo:
            write_json_atomic(out / "targets.json", {"key": key, "spec": spec})
    return out


EXTRACT_LOCK = ".extract.lock"  # inside a target cache directory


@contextlib.contextmanager
def _extraction_lock(out: Path) -> Iterator[None]:
    """Wait for an exclusive OS lock on the cache directory `out` (released by the OS
    however the holder exits).

    Processes that need the same targets at once take turns: the first extracts, the next finds its
    shards. That is the case of data-parallel ranks started each on its own (torchrun, SLURM), which
    set up their data before any process group exists; Lightning's own launcher starts the other
    ranks after rank 0 has set up."""
    fd = os.open(out / EXTRACT_LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def load_shard(directory: Path, seed: int) -> dict:
    """One episode's targets, verified against their digest."""
    path = directory / f"episode_{seed:06d}.pt"
    verify(
        path,
        f"remove it and its .sha256 to extract that episode again ({directory} keeps the others)",
    )
    return torch.load(path, weights_only=True)


def _binned(values: np.ndarray, by: np.ndarray, edges: tuple[float, ...], unit: str) -> list[dict]:
    labels = [f"< {edges[0]} {unit}"] + [
        f"[{a}, {b}) {unit}" for a, b in zip(edges[:-1], edges[1:], strict=True)
    ]
    labels.append(f">= {edges[-1]} {unit}")
    index = np.digitize(by, edges)
    return [
        {
            "bin": label,
            "count": int((index == i).sum()),
            "mean": float(values[index == i].mean()) if (index == i).any() else None,
            "median": float(np.median(values[index == i])) if (index == i).any() else None,
        }
        for i, label in enumerate(labels)
    ]


def ceiling(shards: list[dict]) -> dict:
    """Target magnitudes before any student: |dF| by true contact force, |dD| by cache
    age (normalized units).

    Magnitude of a sample = mean absolute value over its K steps and pose channels.
    """
    cat = lambda key: torch.cat([s[key] for s in shards])  # noqa: E731
    force_mag = cat("force_target").abs().mean((1, 2)).numpy()
    delay_mag = cat("delay_target").abs().mean((1, 2)).numpy()
    contact = cat("contact_force").numpy()
    age = torch.cat([s["timing"][:, 0] for s in shards]).numpy()
    return {
        "samples": int(len(force_mag)),
        "force_target_by_contact": _binned(force_mag, contact, CONTACT_BINS_N, "N"),
        "delay_target_by_cache_age": _binned(delay_mag, age, AGE_BINS_S, "s"),
    }
