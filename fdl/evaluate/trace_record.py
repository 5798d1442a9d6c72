"""The committed trace behind Fig. 3: one ForceDelta trial on button_pressing per model seed, kept
under `<root>/fig3/` so that `fdl report` draws the figure without any run directory.

    path = write(eval_dir, root="results", command="fdl paper ...")  # None: nothing to keep
    found = load("results")   # [(meta, arrays)] in path order

The trial is the one the evaluation's own trace plot shows (fdl.evaluate.pipeline.trace_plots: the
first traced successful trial with contact, else the traced trial with most force); `fdl paper`
traces every ForceDelta trial of the task's Table II group, so the figure shows a success wherever
the model has one. The file is `<root>/fig3/<task>-full-seed<model seed>.npz`: the trace's arrays
(fdl.deploy.trace.FIELDS, N ticks) and `meta`, a JSON string: task, method, model_seed, seed (the
trial's evaluation seed), seed_split, success, peak_force_n, config_sha256, code_sha256, command.
It is an npz, not a JSON file, so the records' loader (fdl.evaluate.records.load) never reads it.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from fdl.deploy.trace import FIELDS
from fdl.evaluate import records as records_of
from fdl.evaluate.pipeline import PREFERRED_TRACE_TASK as TASK  # the paper's qualitative figure

METHOD = "full"
DIRECTORY = "fig3"


def write(
    eval_dir: str | Path, root: str | Path = "results", command: str | None = None
) -> Path | None:
    """Keep the ForceDelta trace that a finished evaluation's trace plot shows on TASK (replacing
    the file of the same model seed); None when the evaluation traced no ForceDelta trial of
    TASK."""
    eval_dir = Path(eval_dir)
    summary = json.loads((eval_dir / "summary.json").read_text())
    picked = (summary.get("traces") or {}).get(METHOD)
    if picked is None or picked["task"] != TASK:
        return None
    # the cell's record (fdl.evaluate.records) carries the trial and its provenance
    record = next(
        r
        for r in records_of.from_evaluation(eval_dir, "table2", command)
        if (r.task, r.method) == (TASK, METHOD)
    )
    trial = next(t for t in record.trials if t.seed == picked["seed"])
    meta = {
        "task": TASK,
        "method": METHOD,
        "model_seed": record.model_seed,
        "seed": trial.seed,
        "seed_split": record.seed_split,
        "success": bool(trial.success),
        "peak_force_n": float(trial.peak_force_n),
        "config_sha256": record.config_sha256,
        "code_sha256": (record.environment.get("code") or {}).get("sha256"),
        "command": record.command,
    }
    with np.load(eval_dir / trial.trace_path) as saved:
        arrays = {k: saved[k] for k in FIELDS}
    path = Path(root) / DIRECTORY / f"{TASK}-{METHOD}-seed{meta['model_seed']}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".npz")
    os.close(fd)
    np.savez_compressed(tmp, meta=np.array(json.dumps(meta, sort_keys=True)), **arrays)
    os.replace(tmp, path)
    return path


def load(root: str | Path = "results") -> list[tuple[dict, dict[str, np.ndarray]]]:
    """Every kept trace under root (none if it has none), as (meta, arrays), in path order; a file
    without the trace's fields is a ValueError naming it."""
    found = []
    for path in sorted((Path(root) / DIRECTORY).glob("*.npz")):
        with np.load(path) as saved:
            missing = [k for k in ("meta", *FIELDS) if k not in saved]
            if missing:
                raise ValueError(
                    f"{path} lacks {missing}: re-make it with fdl paper --tables table2 --tasks "
                    f"{TASK} or delete it"
                )
            found.append((json.loads(str(saved["meta"])), {k: saved[k] for k in FIELDS}))
    return found
