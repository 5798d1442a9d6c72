"""Cache ages: the summary (fdl.conventions.cache_age), the stage-3 record, the loop's counts and
the study's report."""

import json

import numpy as np
import pytest
import torch

from fdl.config import compose
from fdl.conventions.cache_age import BIN_S, age_summary, histogram_edges, outside_range
from fdl.evaluate import plots
from fdl.evaluate.age_report import cache_age_report
from fdl.evaluate.metrics import ROW_FIELDS, TrialResult, summarize


def test_the_summary_has_the_range_quantiles_and_a_fixed_bin_histogram():
    ages = np.array([0.19, 0.2, 0.25, 0.41, 0.6])
    s = age_summary(ages)
    assert (s["n"], s["min"], s["max"]) == (5, 0.19, 0.6)
    assert s["quantiles"]["0.5"] == pytest.approx(0.25)
    edges = np.asarray(s["histogram"]["edges"])
    assert edges[0] == 0.0 and np.allclose(np.diff(edges), BIN_S) and edges[-1] > 0.6
    assert sum(s["histogram"]["counts"]) == 5
    assert np.array_equal(histogram_edges(0.6), np.arange(len(histogram_edges(0.6))) * BIN_S)
    json.dumps(s)  # plain floats and lists
    empty = age_summary([])
    assert empty["n"] == 0 and empty["max"] is None and empty["histogram"]["counts"] == []


def test_fractions_outside_the_trained_range():
    trained = age_summary([0.15, 0.6])
    f = outside_range([0.1, 0.2, 0.5, 0.7, 0.8], trained)
    assert f == pytest.approx({"below": 0.2, "above": 0.4, "outside": 0.6})
    assert outside_range([0.6 + 1e-9], trained)["above"] == 0.0  # within the timestamp tolerance
    assert outside_range([0.3], None) == {"below": None, "above": None, "outside": None}


def test_the_stage3_checkpoint_records_the_trained_cache_ages(tmp_path):
    from fdl.stages.student import StudentModule, load_student

    cfg = compose(["smoke"])
    ages = torch.tensor([0.2, 0.3, 0.45, 0.62])
    module = StudentModule(cfg, n_arms=1, d_prefix=cfg.model.d_model, cache_ages=ages)
    ckpt = {"hyper_parameters": dict(module.hparams), "state_dict": module.state_dict()}
    module.on_save_checkpoint(ckpt)
    torch.save(ckpt, tmp_path / "student.ckpt")
    loaded = load_student(str(tmp_path / "student.ckpt"))
    assert loaded.cache_age == age_summary(ages.double().numpy())
    assert loaded.cache_age["max"] == pytest.approx(0.62)
    del ckpt["cache_age"]  # a checkpoint from before the record
    torch.save(ckpt, tmp_path / "old.ckpt")
    assert load_student(str(tmp_path / "old.ckpt")).cache_age is None


def _trial(latency, ages, beyond=0, stale=0, method="full"):
    return TrialResult(
        method=method,
        task="usb_insertion",
        env_variant="default",
        n_arms=1,
        seed=0,
        trial=0,
        additional_latency_s=latency,
        success=True,
        failed=False,
        completion_s=5.0,
        peak_force_n=1.0,
        duration_s=8.0,
        reference_queries=40,
        student_queries=700,
        student_fraction=0.9,
        wall_s=1.0,
        corrections_beyond_range=beyond,
        stale_reference_ticks=stale,
        cache_ages=np.asarray(ages, np.float64),
    )


def test_the_counts_are_trial_columns_and_summed_in_the_summaries():
    trials = [_trial(0.0, [0.2], beyond=3, stale=1), _trial(0.0, [0.3], beyond=4)]
    assert {"corrections_beyond_range", "stale_reference_ticks"} <= set(ROW_FIELDS)
    assert "cache_ages" not in ROW_FIELDS
    back = TrialResult.from_row(trials[0].row())
    assert (back.corrections_beyond_range, back.stale_reference_ticks, back.cache_ages) == (
        3,
        1,
        None,
    )
    s = summarize(trials)
    assert (s["corrections_beyond_range"], s["stale_reference_ticks"]) == (7, 1)


def test_the_report_compares_every_study_point_with_the_training_ages(tmp_path):
    trained = age_summary(np.linspace(0.15, 0.6, 50))
    trials = [
        _trial(0.0, np.linspace(0.19, 0.4, 30)),
        _trial(0.0, np.linspace(0.2, 0.41, 30)),
        _trial(0.2, np.linspace(0.39, 0.79, 40), beyond=18),
        _trial(0.2, [], method="temporal_teacher"),
    ]
    report = cache_age_report(trials, {("full", "usb_insertion"): trained})
    (group,) = report["groups"]
    assert group["training"] == trained and [
        p["additional_latency_s"] for p in group["points"]
    ] == [0.0, 0.2]
    base, late = group["points"]
    assert (
        base["trials"] == 2 and base["deployed"]["n"] == 60 and base["fraction"]["outside"] == 0.0
    )
    assert late["deployed"]["max"] == pytest.approx(0.79) and late["corrections_beyond_range"] == 18
    assert late["fraction"]["above"] == pytest.approx(np.mean(np.linspace(0.39, 0.79, 40) > 0.6))
    json.dumps(report)
    path = plots.plot_cache_age(report, tmp_path / "plots" / "cache_age.png")
    assert path.is_file() and path.stat().st_size > 1000
    # a checkpoint without the record
    unknown = cache_age_report(trials, {("full", "usb_insertion"): None})
    assert unknown["groups"][0]["points"][1]["fraction"]["above"] is None
    assert plots.plot_cache_age(unknown, tmp_path / "unknown.png").is_file()
