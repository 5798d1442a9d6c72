"""How well the student predicts each correction as the reference ages: its FVE by cache age.

    report = run(cfg, latencies=[0.0, 0.1, 0.2], episodes=5)   # age_accuracy.json, stage-3 run
                                                 # (its paths relative to run.root)

Two sources of (learned, true) correction pairs, each binned by the query's cache age t_s - t_k:
  held_out  the stage-3 validation windows (targets extracted from the demonstrations)
  deployed  the student queries of `full` episodes at each added reference latency, the true
            corrections computed live at every query (deploy.oracle=observe, fdl.deploy.oracle):
            the states the policy itself visits, at the ages deployment reaches
Per bin of AGE_EDGES_S: the number of queries, the FVE of dF and dD (1 - SSE / SST over every valid
step and pose channel, in the student's normalized coordinates, SST about the bin's own mean), their
RMSE, and the fraction of the bin's queries older than the student's trained maximum (those the
executor's stale_reference rule handles). The episodes run on validation seeds, one at a time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from fdl import provenance, runs
from fdl.deploy.loop import run_episode
from fdl.deploy.policy import build_policy
from fdl.evaluate.rollouts import eval_seeds, trial_env, trial_jobs
from fdl.stages.student import load_student
from fdl.training import datamodule, ensure

AGE_EDGES_S = (0.0, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, math.inf)
PARTS = ("force", "delay")


class AgeBins:
    """Running sums of (learned, true) pairs per age bin and part (see add)."""

    def __init__(self, trained_max_s: float | None):
        self.trained_max_s = trained_max_s
        shape = (len(AGE_EDGES_S) - 1,)
        self.n, self.older = np.zeros(shape, np.int64), np.zeros(shape, np.int64)
        self.sums = {p: {k: np.zeros(shape) for k in ("sse", "y", "y2", "m")} for p in PARTS}

    def add(self, ages: np.ndarray, learned: dict, true: dict, mask: np.ndarray) -> None:
        """ages (N,) s; learned/true {part: (N, K, D)}; mask (N, K) of the valid steps."""
        bins = np.searchsorted(AGE_EDGES_S, ages, side="right") - 1
        limit = math.inf if self.trained_max_s is None else self.trained_max_s + 1e-6
        np.add.at(self.n, bins, 1)
        np.add.at(self.older, bins, (ages > limit).astype(np.int64))
        m = mask[..., None].astype(np.float64)
        for part in PARTS:
            y, e = true[part].astype(np.float64), learned[part].astype(np.float64) - true[part]
            count = np.broadcast_to(m, y.shape)
            for key, value in (("sse", e**2 * m), ("y", y * m), ("y2", y**2 * m), ("m", count)):
                np.add.at(self.sums[part][key], bins, value.sum(axis=(1, 2)))

    def report(self) -> list[dict]:
        rows = []
        for i in range(len(self.n)):
            if self.n[i] == 0:
                continue
            row = {"age_from_s": AGE_EDGES_S[i], "age_to_s": AGE_EDGES_S[i + 1]}
            row |= {
                "queries": int(self.n[i]),
                "older_than_trained": float(self.older[i] / self.n[i]),
            }
            for part in PARTS:
                s = {k: v[i] for k, v in self.sums[part].items()}
                sst = s["y2"] - s["y"] ** 2 / max(s["m"], 1.0)
                row[f"fve_{part}"] = float(1.0 - s["sse"] / sst) if sst > 1e-12 else None
                row[f"rmse_{part}"] = float(math.sqrt(s["sse"] / max(s["m"], 1.0)))
            rows.append(row)
        return rows


def held_out(student, batches: Iterable[dict], trained_max_s: float | None) -> list[dict]:
    """The age bins of a StudentModule's predictions on batches of stage-3 windows."""
    bins = AgeBins(trained_max_s)
    with torch.no_grad():
        for batch in batches:
            d_force, d_delay = student(batch)
            bins.add(
                batch["cache_age"].double().numpy(),
                {"force": d_force.numpy(), "delay": d_delay.numpy()},
                {"force": batch["force_target"].numpy(), "delay": batch["delay_target"].numpy()},
                batch["step_mask"].numpy(),
            )
    return bins.report()


def deployed(cfg: DictConfig, latency_s: float, episodes: int, trained_max_s: float | None) -> dict:
    """The age bins of `full`'s queries in `episodes` validation episodes at +`latency_s`."""
    ocfg = OmegaConf.merge(cfg, {"deploy": {"oracle": "observe", "seed_split": "validation"}})
    seeds = eval_seeds(ocfg, str(cfg.task.name), episodes)
    jobs = trial_jobs(ocfg, ["full"], seeds, additional_latency_s=latency_s)
    policy, bins, outcomes = build_policy(jobs[0].spec), AgeBins(trained_max_s), []
    for job in jobs:
        env = trial_env(job)
        try:
            result = run_episode(env, policy, job.agent, job.seed)
        finally:
            env.close()
        outcomes.append(bool(result.success))
        seen = policy.observed
        if seen:
            bins.add(
                np.array([o.cache_age_s for o in seen]),
                {p: torch.stack([o.learned[j] for o in seen]).numpy() for j, p in enumerate(PARTS)},
                {p: torch.stack([o.true[j] for o in seen]).numpy() for j, p in enumerate(PARTS)},
                np.ones((len(seen), seen[0].true[0].shape[0]), bool),
            )
    return {
        "latency_s": latency_s,
        "seeds": seeds,
        "successes": sum(outcomes),
        "bins": bins.report(),
    }


def run(cfg: DictConfig, latencies: list[float], episodes: int) -> dict:
    """Ensure stage 3 of `cfg`, bin its student's accuracy by age on the validation windows and in
    `episodes` deployed episodes per added latency, and write age_accuracy.json into the stage-3
    run."""
    ensure("stage3", cfg)
    start = time.perf_counter()
    student_ckpt = runs.checkpoint(cfg, "stage3")
    student = load_student(str(student_ckpt))
    trained = student.cache_age or {}
    trained_max = trained.get("max")
    dm = datamodule("stage3", cfg)
    dm.setup("validate")
    report = {
        "task": str(cfg.task.name),
        "profile": str(cfg.run.profile),
        "model_seed": int(cfg.run.seed),
        "student": str(student_ckpt),
        "trained_cache_age_s": {k: trained.get(k) for k in ("min", "max", "quantiles")},
        "age_edges_s": [e if math.isfinite(e) else None for e in AGE_EDGES_S],
        "held_out": held_out(student, dm.val_dataloader(), trained_max),
        "deployed": [deployed(cfg, float(x), episodes, trained_max) for x in latencies],
    }
    report["seconds"] = round(time.perf_counter() - start, 1)
    out = runs.run_dir(cfg, "stage3") / "age_accuracy.json"
    runs.write_json_atomic(out, provenance.portable(report, cfg.run.root))
    return report | {"path": str(out)}


def markdown(report: dict) -> str:
    """The report as one table: a row per source (held-out or added latency) and age bin."""
    lines = [
        "| source | age (ms) | queries | older than trained | FVE dF | FVE dD | RMSE dF "
        "| RMSE dD |",
        "|---|---|---|---|---|---|---|---|",
    ]
    sources = [("held-out windows", report["held_out"])] + [
        (f"+{1000 * d['latency_s']:.0f} ms, {d['successes']}/{len(d['seeds'])} ok", d["bins"])
        for d in report["deployed"]
    ]

    def cell(x) -> str:
        return "-" if x is None else f"{x:.2f}"

    for name, rows in sources:
        for r in rows:
            hi = "inf" if not math.isfinite(r["age_to_s"]) else f"{1000 * r['age_to_s']:.0f}"
            lines.append(
                f"| {name} | {1000 * r['age_from_s']:.0f}-{hi} | {r['queries']} | "
                f"{r['older_than_trained']:.0%} | {cell(r['fve_force'])} | {cell(r['fve_delay'])} "
                f"| {cell(r['rmse_force'])} | {cell(r['rmse_delay'])} |"
            )
    return "\n".join(lines)
