"""Committed records of the evaluations of record: one small JSON file per cell, from which
`fdl report` builds RESULTS.md without any run directory (docs/evaluation.md,
"Records and RESULTS.md").

    paths = write(eval_dir, "table2", root="results", command="fdl eval ...")
        # one record per cell of an evaluation
    found = load("results")                                                # every record, validated

A cell is (table, task, method, model seed, additional latency); its record lives at
`<root>/<table>/<task>/<method>-seed<model seed>[-<latency>ms].json` and holds every trial of the
cell (the per-trial fields of fdl.evaluate.metrics.ROW_FIELDS, trace and video paths left out), the
evaluation seeds, the config's digest (the resolved config without run.root / data.root, which say
where and not what), the model seed, the profile, the environment variant, the seed split, the
environment (fdl.provenance: the code digest included), the evaluation's timing (training and
rollout seconds; absent from records made before it was kept) and the command that made it.
Writing a cell again replaces its record; a record that does not validate is a ValueError naming
the file.
"""

from __future__ import annotations

import hashlib
import json
import os
import shlex
from dataclasses import dataclass
from pathlib import Path

from omegaconf import OmegaConf

from fdl.evaluate.metrics import ROW_FIELDS, TrialResult
from fdl.methods import METHODS
from fdl.runs import write_json_atomic
from sim import TASKS

SCHEMA = 1
TABLES = ("table2", "table4", "latency", "unseen")
LEFT_OUT = ("trace_path", "video_path")  # media of the run directory, not committed
CELL_FIELDS = ("table", "task", "method", "model_seed", "additional_latency_ms")
FIELDS = (
    "schema",
    *CELL_FIELDS,
    "env_variant",
    "profile",
    "seed_split",
    "seeds",
    "config_sha256",
    "command",
    "environment",
    "trials",
)


@dataclass(frozen=True)
class Record:
    """One cell: its key fields, its provenance and its trials (TrialResult, in trial order)."""

    table: str
    task: str
    method: str
    model_seed: int
    additional_latency_ms: int
    env_variant: str
    profile: str
    seed_split: str
    seeds: tuple[int, ...]
    config_sha256: str
    command: str | None
    environment: dict
    trials: tuple[TrialResult, ...]
    # the evaluation's (fdl.evaluate.pipeline): train_s, eval_s, workers, ...
    timing: dict | None = None

    @property
    def successes(self) -> int:
        return sum(bool(t.success) for t in self.trials)

    def relative_path(self) -> Path:
        latency = f"-{self.additional_latency_ms}ms" if self.table == "latency" else ""
        return Path(self.table) / self.task / f"{self.method}-seed{self.model_seed}{latency}.json"

    def as_json(self) -> dict:
        rows = [{k: v for k, v in t.row().items() if k not in LEFT_OUT} for t in self.trials]
        return {
            "schema": SCHEMA,
            **{k: getattr(self, k) for k in FIELDS[1:-1]},
            "seeds": list(self.seeds),
            "trials": rows,
            **({"timing": self.timing} if self.timing is not None else {}),
        }


def portable_command(command: str | None) -> str | None:
    """The command without the run.root= / data.root= overrides that name absolute paths (where a
    machine kept its runs, not what they are; the config digest leaves them out too)."""
    if command is None:
        return None
    words = shlex.split(command)
    kept = [
        w
        for w in words
        if not (w.startswith(("run.root=", "data.root=")) and os.path.isabs(w.split("=", 1)[1]))
    ]
    return shlex.join(kept)


def config_digest(config: dict) -> str:
    """sha256 of a resolved config (a dict) without run.root and data.root,
    canonically serialized."""
    what = json.loads(json.dumps(config))
    what.get("run", {}).pop("root", None)
    what.get("data", {}).pop("root", None)
    return hashlib.sha256(
        json.dumps(what, sort_keys=True, separators=(",", ":")).encode()
    ).hexdigest()


def from_evaluation(eval_dir: str | Path, table: str, command: str | None = None) -> list[Record]:
    """The cells of one finished evaluation (its trials.json, summary.json and config.yaml): per
    (task, method, additional latency) of its trials; for `latency`, every latency of the study,
    else only the main trials."""
    if table not in TABLES:
        raise ValueError(f"unknown table {table!r}; choose from {TABLES}")
    eval_dir = Path(eval_dir)
    missing = [
        n for n in ("trials.json", "summary.json", "config.yaml") if not (eval_dir / n).is_file()
    ]
    if missing:
        raise FileNotFoundError(
            f"{eval_dir} is not a finished evaluation (no {', '.join(missing)}): run fdl eval "
            "with --out there first"
        )
    config = OmegaConf.to_container(OmegaConf.load(eval_dir / "config.yaml"), resolve=True)
    if config.get("deploy", {}).get("oracle") is not None:
        raise ValueError(
            f"{eval_dir} ran with deploy.oracle={config['deploy']['oracle']}: an oracle is a "
            "diagnostic and makes no record"
        )
    listing = json.loads((eval_dir / "trials.json").read_text())
    summary = json.loads((eval_dir / "summary.json").read_text())
    environment, timing = summary["environment"], summary.get("timing")
    trials = [TrialResult.from_row(row) for row in listing["trials"]]
    if table != "latency":
        trials = [t for t in trials if t.study == "main"]
    cells: dict[tuple, list[TrialResult]] = {}
    for t in trials:
        cells.setdefault((t.task, t.method, round(1000.0 * t.additional_latency_s)), []).append(t)
    return [
        Record(
            table,
            task,
            method,
            int(config["run"]["seed"]),
            latency,
            str(listing["env_variant"]),
            str(config["run"]["profile"]),
            str(listing["seed_split"]),
            tuple(sorted({t.seed for t in rows})),
            config_digest(config),
            portable_command(command),
            environment,
            tuple(sorted(rows, key=lambda t: t.trial)),
            timing,
        )
        for (task, method, latency), rows in cells.items()
    ]


def write(
    eval_dir: str | Path, table: str, root: str | Path = "results", command: str | None = None
) -> list[Path]:
    """Write the records of an evaluation's cells under root (replacing those of the same
    cells); their paths."""
    paths = []
    for record in from_evaluation(eval_dir, table, command):
        path = Path(root) / record.relative_path()
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, record.as_json())
        paths.append(path)
    return paths


def _parse(path: Path, root: Path) -> Record:
    def bad(problem: str) -> ValueError:
        return ValueError(
            f"record {path}: {problem}; re-make it with fdl eval --record or delete it"
        )

    try:
        payload = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise bad(f"not JSON ({err})") from None
    if not isinstance(payload, dict) or payload.get("schema") != SCHEMA:
        raise bad(f"schema must be {SCHEMA}")
    missing = [k for k in FIELDS if k not in payload]
    if missing:
        raise bad(f"missing fields {missing}")
    if payload["table"] not in TABLES:
        raise bad(f"table {payload['table']!r} is not one of {TABLES}")
    if payload["task"] not in TASKS:
        raise bad(f"task {payload['task']!r} is not one of {sorted(TASKS)}")
    if payload["method"] not in METHODS:
        raise bad(f"method {payload['method']!r} is not a method of fdl.methods")
    rows = payload["trials"]
    if not rows or any(set(ROW_FIELDS) - set(LEFT_OUT) - set(row) for row in rows):
        raise bad(f"trials must be a non-empty list of rows with the fields {list(ROW_FIELDS)}")
    trials = tuple(TrialResult.from_row(row) for row in rows)
    wrong = [t.seed for t in trials if (t.task, t.method) != (payload["task"], payload["method"])]
    if wrong or sorted(t.seed for t in trials) != sorted(payload["seeds"]):
        raise bad("its trials must be the task's and method's, one per listed seed")
    record = Record(
        **{k: payload[k] for k in FIELDS if k not in ("schema", "seeds", "trials")},
        seeds=tuple(payload["seeds"]),
        trials=trials,
        timing=payload.get("timing"),
    )
    if path.relative_to(root) != record.relative_path():
        raise bad(f"its cell belongs at {record.relative_path()}")
    return record


def load(root: str | Path = "results") -> list[Record]:
    """Every record under root (none if root does not exist), in path order."""
    root = Path(root)
    return [_parse(path, root) for path in sorted(root.rglob("*.json"))] if root.is_dir() else []
