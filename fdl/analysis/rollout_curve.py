"""Rollout success along a training run, and what choosing its checkpoint by rollouts would buy.

    report = run(cfg, "temporal_teacher", trials=20)
        # every snapshot of the run the method deploys, rolled out on the validation seeds

A run trained with `trainer.snapshot_every_steps` = N keeps `checkpoints/step-<S>.ckpt` every N
steps (fdl.training). Each snapshot, and last.ckpt, is deployed as `method` on the same
`trials` validation seeds (`deploy.seed_split` is set to validation: a checkpoint chosen here
never sees a test seed): the snapshot replaces the checkpoint of the stage the method deploys (the
teacher of a stage-1 or stage-2 method, the student of a stage-3 one, whose teacher stays its
run's last). The report holds, per step, the success count and each trial's outcome.

What selection by rollouts buys is estimated by cross-fitting, so the estimate carries no
winner's bias: the trials are split into two halves; on each half the step with the most successes
is chosen (ties: the latest step) and scored on the other half against last.ckpt; `selection_gain`
is the mean of the two differences (successes per trial). A gain within the binomial noise of a
half says that choosing by rollouts does not pay at this trial count.

Written to `<run>/rollout_curve-<method>.json`.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from fdl import runs
from fdl.evaluate.rollouts import check_disjoint, eval_seeds, run_jobs, trial_jobs
from fdl.evaluate.specs import method_config
from fdl.methods import method as method_row

SNAPSHOT = re.compile(r"step-(\d+)\.ckpt")


def snapshots(run_dir: Path) -> dict[int, Path]:
    """{step: path} of a run's snapshot checkpoints, by step."""
    found = {
        int(m.group(1)): p
        for p in (run_dir / "checkpoints").glob("step-*.ckpt")
        if (m := SNAPSHOT.fullmatch(p.name))
    }
    return dict(sorted(found.items()))


def success_rate(outcomes: dict[int, list[bool]], step: int, trials: list[int]) -> float:
    """The success rate of `step` over the trial indices `trials`."""
    return sum(outcomes[step][i] for i in trials) / len(trials)


def chosen_step(outcomes: dict[int, list[bool]], trials: list[int]) -> int:
    """The step with the highest success rate on `trials` (ties: the latest step)."""
    return max(outcomes, key=lambda step: (success_rate(outcomes, step, trials), step))


def selection_gain(outcomes: dict[int, list[bool]], last_step: int) -> dict:
    """Cross-fitted value of choosing the step by rollouts: choose on one half of the trials,
    score the choice against `last_step` on the other half, both ways round. Returns the two
    chosen steps and the mean difference in success rate."""
    n = len(outcomes[last_step])
    halves = (list(range(0, n, 2)), list(range(1, n, 2)))
    folds = []
    for choose_on, score_on in (halves, halves[::-1]):
        step = chosen_step(outcomes, choose_on)
        gain = success_rate(outcomes, step, score_on) - success_rate(outcomes, last_step, score_on)
        folds.append({"chosen_step": step, "gain": gain})
    return {"folds": folds, "selection_gain": sum(f["gain"] for f in folds) / len(folds)}


def run(cfg: DictConfig, method: str, trials: int, workers: int = 1) -> dict:
    """Roll out every snapshot of the run `method` deploys (and its last.ckpt) on `trials`
    validation seeds; write and return the report (module docstring)."""
    if trials < 2:
        raise ValueError(f"trials must be at least 2 (two halves for the selection), got {trials}")
    cfg = OmegaConf.merge(cfg, {"deploy": {"seed_split": "validation"}})
    row, mcfg = method_row(method), method_config(cfg, method)
    stage = row.deploys
    run_dir = runs.run_dir(mcfg, stage)
    if not runs.finished(mcfg, stage):
        raise FileNotFoundError(f"{run_dir} is not finished: train it first (fdl train {stage})")
    found = snapshots(run_dir)
    if not found:
        raise FileNotFoundError(
            f"{run_dir}/checkpoints holds no step-<N>.ckpt: retrain the run with "
            "trainer.snapshot_every_steps=N (in a new run.root, or after removing the run)"
        )
    last_step = int(runs.read_metrics(mcfg, stage)["steps"])
    found.setdefault(last_step, runs.checkpoint(mcfg, stage))
    seeds = eval_seeds(cfg, trials=trials)
    check_disjoint(cfg, seeds)
    base = trial_jobs(cfg, [method], seeds)
    field = "student_ckpt" if stage == "stage3" else "teacher_ckpt"
    jobs = [
        dataclasses.replace(job, spec=dataclasses.replace(job.spec, **{field: str(path)}))
        for path in found.values()
        for job in base
    ]
    results = run_jobs(jobs, workers, progress=False, batch=int(cfg.deploy.batch))
    outcomes = {
        step: [bool(r.success) for r in results[k * trials : (k + 1) * trials]]
        for k, step in enumerate(found)
    }
    report = {
        "run": str(run_dir),
        "method": method,
        "stage": stage,
        "seed_split": "validation",
        "seeds": seeds,
        "last_step": last_step,
        "successes": {str(step): sum(o) for step, o in outcomes.items()},
        "outcomes": {str(step): o for step, o in outcomes.items()},
        **selection_gain(outcomes, last_step),
    }
    runs.write_json_atomic(run_dir / f"rollout_curve-{method}.json", report)
    return report
