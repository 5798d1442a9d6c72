"""Force sensitivity of the stage-2 teacher: how much its action chunk depends
on the wrench history.

    report = run(cfg)                  # ensure stage 2, analyse every validation window, write JSON
    report = analyze(teacher, batches, seed)   # the same on any iterable of batches (tests)

For every window, from one shared prefix and with the same seeded noise eps, three chunks are
sampled: conditioned on the recorded wrench history, agnostic (force_history=None: null token +
pose adapter) and conditioned on a measured zero wrench (0 N and 0 Nm at every history step, mask
True: what a sensor reading nothing would give, normalized like any reading). Two probes compare
them with the recorded-history chunk:

  agnostic        P(conditioned, recorded) vs P(agnostic)
  measured_zero   P(conditioned, recorded) vs P(conditioned, zero wrench)   (the control)

and per window three distances:

  pose_norm       mean |difference| over the pose channels and the valid chunk steps, in normalized
                  (z-scored) relative-pose coordinates, the coordinates of the corrections
  translation_mm  mean over the valid ones of the first K chunk steps (and over arms) of the
                  distance between the absolute TCP positions (unnormalized,
                  fdl.conventions.layout.to_absolute), mm
  rotation_deg    the same for the geodesic angle between the absolute TCP rotations, degrees

Windows are stratified by the true contact force norm at t (batch "contact_force", never a model
input): free space (< 1 N) and contact bins [1, 3), [3, 5), [5, 7), >= 7 N; each bin reports count,
mean and median of each distance, as do "contact" (>= 1 N) and "all".
"""

from __future__ import annotations

import time
from collections.abc import Iterable

import numpy as np
import torch

from fdl import runs
from fdl.conventions.layout import to_absolute, unpack
from fdl.conventions.normalizer import measured_zero_history
from fdl.conventions.rotations import rotation_angle
from fdl.data.datamodule import DemoDataModule
from fdl.models.temporal_teacher import TemporalTeacher
from fdl.stages.agnostic import load_teacher
from fdl.training import ensure

FREE_SPACE_N = 1.0
BIN_EDGES = (FREE_SPACE_N, 3.0, 5.0, 7.0)  # N: bin i holds BIN_EDGES[i-1] <= |f| < BIN_EDGES[i]
BINS = ("free", "1-3N", "3-5N", "5-7N", ">=7N")
BIN_RANGES = {
    "free": [0.0, 1.0],
    "1-3N": [1.0, 3.0],
    "3-5N": [3.0, 5.0],
    "5-7N": [5.0, 7.0],
    ">=7N": [7.0, None],
}
PROBES = ("agnostic", "measured_zero")
METRICS = ("pose_norm", "translation_mm", "rotation_deg")
K_STEPS = 5
EPS_SEED_OFFSET = 424_242


def force_bin(contact_force: torch.Tensor) -> torch.Tensor:
    """(N,) contact force norms in N -> (N,) bin indices into BINS (0 = free space, < 1 N)."""
    if not bool(torch.isfinite(contact_force).all()):
        raise ValueError("contact_force contains NaN or inf")
    return torch.bucketize(contact_force.float(), torch.tensor(BIN_EDGES), right=True)


def chunk_distances(
    teacher: TemporalTeacher,
    state: torch.Tensor,
    a: torch.Tensor,
    b: torch.Tensor,
    action_mask: torch.Tensor,
    k_steps: int = K_STEPS,
) -> dict[str, torch.Tensor]:
    """Per-window distances (B,) between two normalized relative chunks (B, H, Da) of the
    query state (B, Ds)."""
    pose = teacher.pose_index
    valid = action_mask.to(a.dtype)
    diff = (a[..., pose] - b[..., pose]).abs().mean(-1)  # (B, H)
    pose_norm = (diff * valid).sum(-1) / valid.sum(-1).clamp_min(1.0)
    norm, n_arms = teacher.normalizer, teacher.n_arms
    s_pos, s_rot, _ = unpack(norm.unnormalize_states(state), n_arms)
    s_pos, s_rot = s_pos[:, None], s_rot[:, None]
    p_a, r_a, _ = to_absolute(s_pos, s_rot, norm.unnormalize_actions(a[:, :k_steps]), n_arms)
    p_b, r_b, _ = to_absolute(s_pos, s_rot, norm.unnormalize_actions(b[:, :k_steps]), n_arms)
    first = valid[:, :k_steps]
    count = first.sum(-1).clamp_min(1.0)
    translation = ((p_a - p_b).norm(dim=-1).mean(-1) * 1000.0 * first).sum(-1) / count
    rotation = (torch.rad2deg(rotation_angle(r_a, r_b)).mean(-1) * first).sum(-1) / count
    return {"pose_norm": pose_norm, "translation_mm": translation, "rotation_deg": rotation}


@torch.no_grad()
def window_sensitivity(
    teacher: TemporalTeacher,
    batch: dict[str, torch.Tensor],
    eps: torch.Tensor,
    k_steps: int = K_STEPS,
) -> dict[str, dict[str, torch.Tensor]]:
    """{probe: {metric: (B,)}} for one batch; eps (B, H, Da) is shared by every
    chunk of a window."""
    state, force, force_mask = batch["state"], batch["force"], batch["force_mask"]
    prefix = teacher.encode_prefix(batch["images"], batch["tokens"], batch["token_mask"])
    recorded = teacher.sample(prefix, state, (force, force_mask), eps, "conditioned")
    zero = measured_zero_history(teacher.normalizer, *force.shape[:2])
    others = {
        "agnostic": teacher.sample(prefix, state, None, eps, "agnostic"),
        "measured_zero": teacher.sample(prefix, state, zero, eps, "conditioned"),
    }
    return {
        probe: chunk_distances(teacher, state, recorded, chunk, batch["action_mask"], k_steps)
        for probe, chunk in others.items()
    }


def _stats(values: np.ndarray) -> dict:
    if values.size == 0:
        return {"mean": None, "median": None}
    return {"mean": float(values.mean()), "median": float(np.median(values))}


def stratify(per_window: dict[str, np.ndarray], contact_force: torch.Tensor) -> dict[str, dict]:
    """{metric: (N,)} per-window values and (N,) contact forces -> {group: {count, metric: {mean,
    median}}} for every bin of BINS, "contact" (>= 1 N) and "all"; empty groups have count 0
    and null statistics."""
    bins = force_bin(contact_force).numpy()
    groups = {name: bins == i for i, name in enumerate(BINS)}
    groups.update(contact=bins > 0, all=np.ones_like(bins, dtype=bool))
    return {
        name: {"count": int(sel.sum()), **{m: _stats(v[sel]) for m, v in per_window.items()}}
        for name, sel in groups.items()
    }


def analyze(
    teacher: TemporalTeacher,
    batches: Iterable[dict[str, torch.Tensor]],
    seed: int = 0,
    k_steps: int = K_STEPS,
) -> dict:
    """The force-sensitivity report of `teacher` on `batches` (the datamodule's batch contract,
    "contact_force" in N).

    Each window's eps (H, Da) is drawn in turn from one generator seeded with `seed`, in window
    order, so the noise of a window does not depend on how the windows are batched.
    """
    teacher = teacher.eval()
    g = torch.Generator().manual_seed(int(seed) + EPS_SEED_OFFSET)
    values = {p: {m: [] for m in METRICS} for p in PROBES}
    contact, episodes = [], []
    for batch in batches:
        b = batch["actions"].shape[0]
        eps = torch.stack(
            [torch.randn((teacher.horizon, teacher.action_dim), generator=g) for _ in range(b)]
        )
        eps = eps.to(batch["actions"])
        out = window_sensitivity(teacher, batch, eps, k_steps)
        for p in PROBES:
            for m in METRICS:
                values[p][m].append(out[p][m].double().cpu())
        contact.append(batch["contact_force"].float().cpu())
        episodes.append(batch["episode"].cpu())
    if not contact:
        raise ValueError("no windows to analyse")
    force = torch.cat(contact)
    probes = {}
    for p in PROBES:
        per_window = {m: torch.cat(v).numpy() for m, v in values[p].items()}
        groups = stratify(per_window, force)
        free, touch = groups["free"], groups["contact"]
        ratio = {
            m: (touch[m]["mean"] / free[m]["mean"])
            if touch[m]["mean"] is not None and free[m]["mean"]
            else None
            for m in METRICS
        }
        probes[p] = {"groups": groups, "contact_over_free_mean": ratio}
    return {
        "windows": int(force.numel()),
        "episodes": sorted({int(e) for e in torch.cat(episodes).tolist()}),
        "k_steps": int(k_steps),
        "seed": int(seed),
        "bins": BIN_RANGES,
        "contact_force_n": {"mean": float(force.mean()), "max": float(force.max())},
        "metrics": {
            "pose_norm": (
                "mean |dP| over pose channels and valid chunk steps (normalized coordinates)"
            ),
            "translation_mm": (
                f"mean TCP position distance over the valid of the first {k_steps} steps, mm"
            ),
            "rotation_deg": (
                f"mean TCP rotation angle over the valid of the first {k_steps} steps, deg"
            ),
        },
        "probes": {
            "agnostic": "conditioned (recorded wrench) vs agnostic (no wrench history)",
            "measured_zero": (
                "conditioned (recorded wrench) vs conditioned (measured zero wrench, mask True)"
            ),
        },
        **{p: probes[p] for p in PROBES},
    }


def markdown_table(report: dict) -> str:
    """One row per contact group: count, then mean / median of pose_norm and
    translation_mm for both probes."""
    head = ["group", "n"] + [f"{p} {m}" for p in PROBES for m in ("pose_norm", "translation_mm")]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    fmt = lambda s: "-" if s["mean"] is None else f"{s['mean']:.4g} / {s['median']:.4g}"  # noqa: E731
    for name in (*BINS, "contact", "all"):
        row = [name, str(report["agnostic"]["groups"][name]["count"])]
        row += [
            fmt(report[p]["groups"][name][m])
            for p in PROBES
            for m in ("pose_norm", "translation_mm")
        ]
        lines.append("| " + " | ".join(row) + " |")
    return (
        "\n".join(lines)
        + "\n(mean / median; pose_norm in normalized units, translation_mm over the first "
        f"{report['k_steps']} steps)"
    )


def run(cfg, threads: int | None = None) -> dict:
    """Ensure stage 2 of `cfg` (and stage 1) is trained, analyse its teacher on all validation
    windows and write force_sensitivity.json into the stage-2 run directory; returns the report.

    `threads` sets torch's CPU threads for the analysis (not for training), restored afterwards;
    None keeps torch's default. On a small shared machine 1 thread is often much
    faster than several.
    """
    ensure("stage2", cfg)
    default_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    try:
        return _run_analysis(cfg)
    finally:
        torch.set_num_threads(default_threads)


def _run_analysis(cfg) -> dict:
    start = time.perf_counter()
    path = runs.checkpoint(cfg, "stage2")
    teacher = load_teacher(str(path), require_agnostic=True)
    dm = DemoDataModule(cfg, normalizer_state=teacher.normalizer.state_dict(), vocab=teacher.vocab)
    dm.setup("validate")
    report = analyze(teacher, dm.val_dataloader(), seed=int(cfg.run.seed))
    report.update(
        task=str(cfg.task.name),
        variant=str(cfg.task.variant),
        profile=str(cfg.run.profile),
        teacher=str(cfg.run.teacher),
        checkpoint=str(path),
        trained_stage=int(teacher.trained_stage),
        val_episodes=[int(e) for e in dm.val_episodes],
        seconds=time.perf_counter() - start,
    )
    out = runs.run_dir(cfg, "stage2") / "force_sensitivity.json"
    report["threads"] = torch.get_num_threads()
    runs.write_json_atomic(out, report)
    report["path"] = str(out)
    return report
