"""An evaluation never loses its trials (fdl.evaluate.journal): outputs checked before the first
trial, each trial kept as it ends, a killed evaluation resumed to the same table, one evaluation per
output directory, no media of methods it did not evaluate. The trials here are synthetic (the
rollouts are tested elsewhere); what is tested is what evaluate() does with them."""

import json
from pathlib import Path

import pytest

import fdl.evaluate.pipeline as evaluation
from fdl.config import compose
from fdl.evaluate import evaluate
from fdl.evaluate.journal import JOURNAL, JournalError, claim, pending
from fdl.evaluate.metrics import TrialResult
from fdl.evaluate.rollouts import eval_seeds
from fdl.evaluate.specs import policy_spec

METHODS = ["temporal_teacher", "no_force_vla"]


def placeholder_runs(cfg, methods):
    """The checkpoint files the methods' specs name (their content is never read here)."""
    for m in methods:
        while True:
            try:
                policy_spec(cfg, m)
                break
            except FileNotFoundError as err:
                path = Path(str(err).split(" needs ")[1].split(", which")[0])
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_bytes(f"weights of {m}".encode())


class Trials:
    """run_jobs' stand-in: a deterministic result per job; `kill_after` raises KeyboardInterrupt (a
    kill) once that many trials have ended in one call."""

    def __init__(self, kill_after=None):
        self.kill_after, self.calls = kill_after, []

    def __call__(self, jobs, workers=1, progress=True, batch=1, backend=None, on_result=None):
        self.calls.append([(job.spec.method, job.seed) for job in jobs])
        results = []
        for i, job in enumerate(jobs):
            if self.kill_after is not None and i == self.kill_after:
                raise KeyboardInterrupt
            success = (job.seed + len(job.spec.method)) % 3 == 0
            result = TrialResult(
                job.spec.method,
                job.task,
                job.env_variant,
                1,
                job.seed,
                job.trial,
                job.agent.additional_latency_s,
                success=success,
                failed=False,
                completion_s=1.0 + job.seed % 5 if success else None,
                peak_force_n=float(job.seed % 7),
                duration_s=1.0,
                reference_queries=5,
                student_queries=0,
                student_fraction=0.0,
                wall_s=0.1,
                peak_true_force_n=float(job.seed % 11),
                study=job.study,
            )
            if on_result is not None:
                on_result(i, result)
            results.append(result)
        return results


@pytest.fixture
def setting(tmp_path, monkeypatch):
    cfg = compose(
        ["smoke"], [f"run.root={tmp_path}/runs", f"data.root={tmp_path}/data", "deploy.batch=4"]
    )
    placeholder_runs(cfg, METHODS)
    monkeypatch.setattr(evaluation, "ensure_methods", lambda *args, **kwargs: [])
    return cfg, tmp_path


def rows(out):
    return [
        {k: v for k, v in r.items() if k != "wall_s"}
        for r in json.loads((out / "trials.json").read_text())["trials"]
    ]


def run(cfg, out, trials, monkeypatch, **kwargs):
    monkeypatch.setattr(evaluation, "run_jobs", trials)
    return evaluate(
        cfg, METHODS, trials=6, out=out, traces=0, progress=False, train=False, **kwargs
    )


def test_a_killed_evaluation_resumes_to_the_table_of_an_uninterrupted_one(setting, monkeypatch):
    cfg, tmp = setting
    whole = tmp / "whole"
    run(cfg, whole, Trials(), monkeypatch)
    killed, resumed = tmp / "killed", Trials()
    with pytest.raises(KeyboardInterrupt):
        run(cfg, killed, Trials(kill_after=9), monkeypatch)  # trial 10 of 12 never ends
    journal = killed / JOURNAL
    assert len(journal.read_text().splitlines()) == 1 + 9  # the plan, then every trial as it ended
    run(cfg, killed, resumed, monkeypatch)
    # the lockstep groups of 4 (per method: 4 + 2 trials) with a trial missing ran again,
    # whole; the rest did not
    last_group = eval_seeds(cfg, trials=6)[4:]
    assert sorted(resumed.calls[0]) == sorted((m, s) for m in METHODS for s in last_group)
    assert (
        rows(killed) == rows(whole)
        and (killed / "tables.md").read_text() == (whole / "tables.md").read_text()
    )
    assert not journal.exists()  # the outputs are complete


def test_a_journal_of_another_plan_is_refused_by_name(setting, monkeypatch):
    cfg, tmp = setting
    with pytest.raises(KeyboardInterrupt):
        run(cfg, tmp / "e", Trials(kill_after=3), monkeypatch)
    other = compose(["smoke"], [f"run.root={tmp}/runs", f"data.root={tmp}/data", "deploy.batch=2"])
    with pytest.raises(
        JournalError, match=rf"{tmp / 'e' / JOURNAL} holds the trials of another evaluation"
    ):
        run(other, tmp / "e", Trials(), monkeypatch)


def test_outputs_are_checked_before_the_first_trial_and_one_evaluation_writes_them(
    setting, monkeypatch
):
    cfg, tmp = setting
    trials = Trials()
    (tmp / "a-file").write_text("")
    with pytest.raises(ValueError, match="a-file is a file: name a directory"):
        run(cfg, tmp / "a-file", trials, monkeypatch)
    with (
        claim(tmp / "busy"),
        pytest.raises(ValueError, match=r"another evaluation into .*busy .*is running \(pid"),
    ):
        run(cfg, tmp / "busy", trials, monkeypatch)
    assert trials.calls == []  # no trial ran


def test_media_of_methods_the_evaluation_did_not_run_are_removed(setting, monkeypatch):
    cfg, tmp = setting
    out = tmp / "e"
    for name in (
        "traces/forcevla-usb_insertion-104000.npz",
        "videos/forcevla-usb_insertion-104000.gif",
        "plots/trace_forcevla.png",
        "plots/dataset_episode0.png",
    ):
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_bytes(b"")
    run(cfg, out, Trials(), monkeypatch)
    left = sorted(
        str(p.relative_to(out)) for p in out.rglob("*") if p.is_file() and p.parent.name != "tb"
    )
    assert "plots/dataset_episode0.png" in left  # not an evaluation's file
    assert not [p for p in left if "forcevla" in p]


def test_pending_runs_every_group_with_a_trial_missing_whole():
    jobs = [
        type("Job", (), {"spec": spec})() for spec in "ab" * 5
    ]  # two specs, interleaved, 5 trials each
    assert pending(jobs, 1, {0: None, 3: None}) == [1, 2, 4, 5, 6, 7, 8, 9]
    done = {
        i: None for i in (0, 2, 4, 6, 1)
    }  # spec a: groups [0, 2, 4], [6, 8]; spec b: [1, 3, 5], [7, 9]
    assert pending(jobs, 3, done) == [1, 3, 5, 6, 7, 8, 9]
