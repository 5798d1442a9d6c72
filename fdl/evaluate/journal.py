"""An evaluation's finished trials kept durably as they end, so a killed evaluation
resumes where it stopped.

    with claim(out):                              # one evaluation per output directory (an OS lock)
        journal = Journal(out, plan_key(jobs, batch))
            # out/trials.journal.jsonl of this very plan, or a new one
        done = journal.finished()             # {job index: TrialResult} written by earlier attempts
        todo = pending(jobs, batch, done)      # the job indices still to run: whole lockstep groups
        journal.append(i, result)           # as each trial ends: its media saved, one line, fsync'd
        journal.remove()                              # once trials.json and the summary are written

The journal's first line is the plan's key: a digest of every job (method, checkpoints and their
content, seeds, loop settings, env, what is traced) and the batch width, so a journal of another
plan (a changed config, a retrained run, another --batch) is never resumed: the evaluation refuses
it by name. Each later line is one trial's row (fdl.evaluate.metrics.TrialResult.row, its trace and
video already written under out). A lockstep batch is resumed whole: a group
(fdl.evaluate.rollouts.batch_groups) with any trial missing runs again in full, so every trial of a
resumed evaluation ran in the batch it runs in uninterrupted, and the results are the same.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from fdl import runs
from fdl.digests import digest_path, sha256
from fdl.evaluate.metrics import TrialResult
from fdl.evaluate.rollouts import TrialJob, batch_groups

JOURNAL = "trials.journal.jsonl"
LOCK = ".evaluation.lock"


class JournalError(ValueError):
    """A journal this evaluation cannot resume (another plan's, or unreadable)."""


def _content(path: str | None) -> str | None:
    """A checkpoint's content digest (its recorded one when it has it), so a retrained run
    changes the plan key."""
    if path is None or not Path(path).is_file():
        return None
    recorded = digest_path(path)
    return recorded.read_text().split()[0] if recorded.is_file() else sha256(path)


def plan_key(jobs: list[TrialJob], batch: int) -> str:
    """A digest of everything the plan's trials depend on (see the module doc)."""
    h = hashlib.sha256(f"batch={int(batch)}".encode())
    checkpoints: dict[str, str | None] = {}
    for job in jobs:
        h.update(repr(dataclasses.astuple(job)).encode())
        for path in (job.spec.teacher_ckpt, job.spec.student_ckpt, job.spec.student_onnx):
            if path is not None and path not in checkpoints:
                checkpoints[path] = _content(path)
    h.update(json.dumps(checkpoints, sort_keys=True).encode())
    return h.hexdigest()


def pending(jobs: list[TrialJob], batch: int, done: dict[int, TrialResult]) -> list[int]:
    """The job indices to run: every lockstep group with a trial missing from `done`, whole
    (batch 1: each trial)."""
    groups = [[i] for i in range(len(jobs))] if batch == 1 else batch_groups(jobs, batch)
    return sorted(i for group in groups if any(j not in done for j in group) for i in group)


def _result(line: dict) -> TrialResult:
    result = TrialResult.from_row(line["row"])
    if line.get("cache_ages") is not None:
        result.cache_ages = np.asarray(line["cache_ages"], np.float64)
    return result


class Journal:
    """out/trials.journal.jsonl of one plan (see the module doc)."""

    def __init__(self, out: Path, key: str):
        self.path, self.key = Path(out) / JOURNAL, key
        if not self.path.is_file():
            self._write_line({"plan": key})

    def _lines(self) -> list[dict]:
        rows = []
        for n, line in enumerate(self.path.read_text().splitlines()):
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                if n == 0:
                    raise JournalError(
                        f"{self.path} is unreadable: remove it to evaluate from the first trial"
                    ) from None
                break  # a line cut by a kill: the trials before it are kept
        return rows

    def finished(self) -> dict[int, TrialResult]:
        """{job index: result} of the trials earlier attempts of this plan finished."""
        lines = self._lines()
        if not lines or lines[0].get("plan") != self.key:
            raise JournalError(
                f"{self.path} holds the trials of another evaluation (another config, batch width "
                "or trained runs): remove it, or choose another --out, to evaluate this one"
            )
        return {int(line["index"]): _result(line) for line in lines[1:]}

    def _write_line(self, record: dict) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(record, default=float) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def append(self, index: int, result: TrialResult) -> None:
        """Record one finished trial (its media already saved and its paths set on it)
        with its cache ages."""
        ages = (
            None
            if result.cache_ages is None
            else np.asarray(result.cache_ages, np.float64).tolist()
        )
        self._write_line({"index": int(index), "row": result.row(), "cache_ages": ages})

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)


@contextlib.contextmanager
def claim(out: Path) -> Iterator[None]:
    """Hold an exclusive lock on the output directory `out` (created, checked writable) for one
    evaluation; a ValueError naming the holder where another evaluation writes there, or where `out`
    cannot be written."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file: name a directory (it is created)")
    try:
        probe = out / f".write-check-{os.getpid()}"
        out.mkdir(parents=True, exist_ok=True)
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise ValueError(
            f"cannot write the evaluation's outputs to {out} ({err.strerror}): choose a writable "
            "--out or run.root"
        ) from None
    with runs.exclusive(out / LOCK, f"evaluation into {out} (choose another --out to run both)"):
        yield
