"""Pooling the evaluations of several model seeds (fdl.analysis.model_seeds)."""

import json

import numpy as np
import pytest

from fdl.analysis import model_seeds
from fdl.evaluate.metrics import TrialResult


def _trial(method, latency, trial, success):
    return TrialResult(
        method=method,
        task="usb_insertion",
        env_variant="default",
        n_arms=1,
        seed=100000 + trial,
        trial=trial,
        additional_latency_s=latency,
        success=success,
        failed=not success,
        completion_s=None,
        peak_force_n=5.0,
        duration_s=10.0,
        reference_queries=1,
        student_queries=1,
        student_fraction=0.5,
        wall_s=1.0,
        study="latency",
    )


def _write(path, successes):
    """successes: {(method, latency): [bool per trial]} -> an evaluation directory."""
    path.mkdir()
    rows = [
        _trial(m, lat, i, s).row() for (m, lat), ss in successes.items() for i, s in enumerate(ss)
    ]
    (path / "trials.json").write_text(json.dumps({"trials": rows}))
    return path


def test_seeds_side_by_side_pooled_and_paired_against_the_reference(tmp_path):
    a = _write(
        tmp_path / "seed0",
        {
            ("full", 0.0): [1, 1, 1, 0],
            ("temporal_teacher", 0.0): [0, 1, 0, 0],
            ("full", 0.2): [1, 0, 0, 0],
            ("temporal_teacher", 0.2): [1, 1, 0, 0],
        },
    )
    b = _write(
        tmp_path / "seed1",
        {
            ("full", 0.0): [1, 0, 0, 0],
            ("temporal_teacher", 0.0): [0, 0, 0, 0],
            ("full", 0.2): [1, 1, 0, 0],
            ("temporal_teacher", 0.2): [1, 1, 1, 0],
        },
    )
    report = model_seeds.run([a, b], tmp_path / "out", n_boot=200)
    assert list(model_seeds.load([a, b], ["s0", "s1"])) == ["s0", "s1"]
    full = report["methods"]["full"]
    assert full["latency_s"] == [0.0, 0.2]
    assert full["seeds"] == {"seed0": [0.75, 0.25], "seed1": [0.25, 0.5]}
    assert full["spread"] == pytest.approx([0.5, 0.25])
    assert full["pooled"] == pytest.approx([0.5, 0.375])  # 8 trials per point
    assert full["n"] == [8, 8]
    assert all(lo <= p <= hi for p, (lo, hi) in zip(full["pooled"], full["pooled_ci"], strict=True))
    # paired within each seed: full - temporal_teacher over the same environment seeds
    assert full["difference"] == pytest.approx([3 / 8, -2 / 8])
    assert report["methods"]["temporal_teacher"]["difference"] == [None, None]
    table = (tmp_path / "out" / "model_seeds.md").read_text()
    assert "| ForceDelta" in table and "50 [" in table
    assert (tmp_path / "out" / "plots" / "model_seeds.png").stat().st_size > 0


def test_bad_inputs_name_the_problem(tmp_path):
    a = _write(tmp_path / "seed0", {("full", 0.0): [1, 0]})
    with pytest.raises(ValueError, match="at least two"):
        model_seeds.load([a])
    with pytest.raises(ValueError, match="one label per directory"):
        model_seeds.load([a, a], ["only"])
    with pytest.raises(FileNotFoundError, match="trials.json"):
        model_seeds.load([a, tmp_path / "missing"])
    other = _write(tmp_path / "seed1", {("full", 0.1): [1, 0]})
    with pytest.raises(ValueError, match="share no"):
        model_seeds.compare(model_seeds.load([a, other]))


def test_pooling_model_seeds_keeps_the_spread_between_them_in_the_interval():
    from fdl.evaluate import statistics

    weak, strong = (
        np.r_[np.ones(6), np.zeros(14)],
        np.r_[np.ones(13), np.zeros(7)],
    )  # 30 % and 65 %: 35 apart
    two_stage = statistics.model_seed_ci([[weak], [strong]], n_boot=4000)
    trials_only = statistics.stratified_ci([weak, strong], None, n_boot=4000)
    assert two_stage.estimate == pytest.approx(0.475) == pytest.approx(trials_only.estimate)
    assert two_stage.high - two_stage.low > 1.3 * (trials_only.high - trials_only.low)
    assert two_stage.low < 0.35 and two_stage.high > 0.6  # both models' rates stay inside
    # identical models: no extra width
    same = statistics.model_seed_ci([[weak], [weak.copy()]], n_boot=4000)
    pooled = statistics.stratified_ci([weak, weak.copy()], None, n_boot=4000)
    assert same.high - same.low == pytest.approx(pooled.high - pooled.low, abs=0.05)
    with pytest.raises(ValueError, match="two or more seeds"):
        statistics.model_seed_ci([[weak]])
