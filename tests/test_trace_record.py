"""Fig. 3's committed trace (fdl.evaluate.trace_record, `fdl paper`, `fdl report`): the Table II
group of button_pressing traces every ForceDelta trial and keeps the one its trace plot shows (the
first successful trial with contact), with its provenance; `fdl report` draws the figure from
results/ alone; a group of another task keeps nothing. The rollouts are stand-ins (tested
elsewhere); what is tested is which trace is kept and what travels with it."""

import json

import numpy as np
import pytest
from test_evaluate_resume import Trials, placeholder_runs

import fdl.evaluate.pipeline as evaluation
import fdl.paper as paper
from fdl.cli import main
from fdl.deploy.trace import FIELDS
from fdl.evaluate import records, trace_record

METHODS = ("temporal_teacher", "full")
TICKS = 40


def _trace(seed: int) -> dict[str, np.ndarray]:
    """A trace of TICKS ticks whose true contact force rises to `seed % 7` N (one arm)."""
    force = np.concatenate([np.zeros(TICKS // 2), np.full(TICKS // 2, float(seed % 7))])
    wrench = np.zeros((TICKS, 1, 6))
    wrench[:, 0, 2] = force
    arrays = {k: np.zeros((TICKS, 1)) for k in FIELDS}
    arrays |= {
        "time": np.arange(TICKS) / 100.0,
        "wrench": wrench,
        "true_wrench": wrench.copy(),
        "tcp_pos": np.zeros((TICKS, 1, 3)),
        "command_pos": np.zeros((TICKS, 1, 3)),
        "source": np.full(TICKS, 2),
        "reference_id": np.zeros(TICKS, np.int64),
        "query_id": np.arange(TICKS),
        "step": np.zeros(TICKS, np.int64),
        "cache_age_s": np.full(TICKS, 0.2),
        "correction_m": np.full((TICKS, 1), 1e-3 * seed),
    }
    return arrays


class TracedTrials(Trials):
    """Trials' stand-in results, with a trace on every job that asks for one."""

    def __call__(self, jobs, *args, **kwargs):
        results = super().__call__(jobs, *args, **kwargs)
        for job, result in zip(jobs, results, strict=True):
            if job.trace:
                result.trace = _trace(job.seed)
        return results


@pytest.fixture
def argv(tmp_path, monkeypatch):
    """fdl paper's table2 on button_pressing and usb_insertion, two methods, stand-in trials."""
    monkeypatch.setitem(paper.TABLE_METHODS, "table2", METHODS)
    roots = [f"run.root={tmp_path}/runs", f"data.root={tmp_path}/data", "deploy.batch=4"]
    for task in ("button_pressing", "usb_insertion"):
        placeholder_runs(paper.group_config("table2", task, 0, "smoke", roots), METHODS)
    monkeypatch.setattr(evaluation, "ensure_methods", lambda *args, **kwargs: [])
    monkeypatch.setattr(evaluation, "run_jobs", TracedTrials())
    return ["paper", "smoke", *roots, "--tables", "table2", "--seeds", "0", "--trials", "6"]


def test_fdl_paper_keeps_the_trace_fig3_shows_and_fdl_report_draws_it(argv, tmp_path, capsys):
    results = tmp_path / "results"
    assert main([*argv, "--tasks", "usb_insertion", "--results", str(results)]) == 0
    assert trace_record.load(results) == []  # no Fig. 3 task in the group
    assert main([*argv, "--tasks", "button_pressing", "--results", str(results)]) == 0
    [(meta, arrays)] = trace_record.load(results)
    trials = [r for r in records.load(results) if r.task == "button_pressing"]
    full = next(r for r in trials if r.method == "full").trials
    # every ForceDelta trial was traced, so the kept one is the first success with contact
    first = next(t for t in full if t.success and t.peak_force_n > 1.0)
    assert first.trial > 0  # (so a trace of the first trial alone would not be it)
    assert (meta["task"], meta["method"], meta["model_seed"]) == ("button_pressing", "full", 0)
    assert (meta["seed"], meta["success"], meta["seed_split"]) == (first.seed, True, "test")
    assert meta["peak_force_n"] == first.peak_force_n
    # the provenance of the group's records (the command without run.root / data.root)
    assert (meta["config_sha256"], meta["command"]) == (trials[0].config_sha256, trials[0].command)
    assert meta["code_sha256"] == trials[0].environment["code"]["sha256"]
    expected = _trace(first.seed)
    assert set(arrays) == set(FIELDS)
    np.testing.assert_array_equal(arrays["wrench"], expected["wrench"])
    np.testing.assert_array_equal(arrays["correction_m"], expected["correction_m"])
    capsys.readouterr()
    out = tmp_path / "RESULTS.md"
    assert main(["report", "--results", str(results), "--out", str(out)]) == 0
    drawn = [line.split(": ", 1)[1] for line in capsys.readouterr().out.splitlines()]
    figure = tmp_path / "figures" / "fig3-button_pressing-seed0.png"
    assert str(figure) in drawn and figure.stat().st_size > 0


def test_a_kept_trace_without_its_fields_is_refused_by_name(tmp_path):
    directory = tmp_path / trace_record.DIRECTORY
    directory.mkdir()
    np.savez(directory / "button_pressing-full-seed0.npz", meta=np.array(json.dumps({})))
    with pytest.raises(ValueError, match="button_pressing-full-seed0.npz lacks"):
        trace_record.load(tmp_path)
