"""Evaluation: seeds, metrics, bootstrap intervals, tables in the paper's layouts, plots and
the output files."""

import csv
import json
import os

import numpy as np
import pytest
import torch

from fdl.config import ConfigError, compose
from fdl.evaluate import latency_curves, plots, statistics, tables, write_trials
from fdl.evaluate.metrics import ROW_FIELDS, TrialResult, contact_events, summarize, task_average
from fdl.evaluate.rollouts import check_disjoint, eval_seeds
from sim import TASKS


def trial(
    method,
    task="usb_insertion",
    seed=0,
    success=True,
    peak=10.0,
    completion=5.0,
    env_variant="default",
    n_arms=1,
    latency=0.0,
    study="main",
    safety_stop=False,
    student_input=None,
    teacher_input=None,
):
    return TrialResult(
        method=method,
        task=task,
        env_variant=env_variant,
        n_arms=n_arms,
        seed=seed,
        trial=seed,
        additional_latency_s=latency,
        success=success,
        failed=False,
        completion_s=completion if success else None,
        peak_force_n=peak,
        duration_s=8.0,
        reference_queries=40,
        student_queries=700,
        student_fraction=0.9,
        wall_s=1.0,
        study=study,
        safety_stop=safety_stop,
        peak_true_force_n=2.0 * peak,
        student_wrench_input_max_n=student_input,
        teacher_wrench_input_max_n=teacher_input,
    )


def synthetic(
    methods=("full", "temporal_teacher", "reference_only"),
    tasks=("usb_insertion", "button_pressing"),
    n=10,
    seed=0,
):
    rng = np.random.default_rng(seed)
    p = {"full": 0.8, "temporal_teacher": 0.6, "reference_only": 0.4}
    return [
        trial(
            m,
            task,
            i,
            bool(rng.random() < p.get(m, 0.5)),
            float(rng.uniform(5, 20)),
            float(rng.uniform(3, 9)),
        )
        for task in tasks
        for i in range(n)
        for m in methods
    ]


# --- seeds ----------------------------------------------------------------------------------------


def test_eval_seeds_are_paired_per_task_and_disjoint_from_training(tmp_path):
    cfg = compose(["smoke"], [f"data.root={tmp_path}"])
    seeds = eval_seeds(cfg, "usb_insertion", 5)
    assert seeds == [100000 + 1000 * TASKS.index("usb_insertion") + i for i in range(5)]
    assert set(seeds).isdisjoint(eval_seeds(cfg, "button_pressing", 5))
    check_disjoint(cfg, seeds)
    with pytest.raises(ValueError, match="seed_base"):
        check_disjoint(cfg, [0, 1])  # training collection seeds 0 .. episodes-1
    with pytest.raises(ValueError, match="trials"):
        eval_seeds(cfg, "usb_insertion", 1001)


# --- metrics --------------------------------------------------------------------------------------


def test_summaries_condition_force_and_time_on_success():
    rows = [
        trial("full", seed=0, success=True, peak=10.0, completion=4.0),
        trial("full", seed=1, success=True, peak=14.0, completion=6.0),
        trial("full", seed=2, success=False, peak=40.0),
    ]
    s = summarize(rows)
    assert s["success_rate"] == pytest.approx(2 / 3) and s["successes"] == 2
    assert s["peak_force_n"]["mean"] == pytest.approx(12.0) and s["peak_force_n"]["n"] == 2
    assert s["completion_s"]["mean"] == pytest.approx(5.0)
    assert s["peak_force_all_n"]["mean"] == pytest.approx(64 / 3)
    assert task_average(
        rows + [trial("full", task="button_pressing", success=False)]
    ) == pytest.approx(1 / 3)
    assert summarize([trial("full", success=False)])["peak_force_n"]["mean"] is None


def test_summaries_report_the_true_peak_and_the_input_audit():
    from fdl.evaluate import input_audit

    trials = [
        trial("full", seed=0, peak=10.0, student_input=3.5),
        trial("full", seed=1, peak=14.0, student_input=7.25),
        trial("full", seed=2, success=False, peak=40.0, student_input=1.0),
        trial("zero_wrench_query", seed=0, student_input=2.0, teacher_input=0.0),
        trial("temporal_teacher", seed=0, teacher_input=9.0),
    ]
    s = summarize(trials[:3])
    # over the successful trials, like peak_force_n
    assert s["peak_true_force_n"]["mean"] == pytest.approx(24.0)
    # over all trials
    assert s["student_wrench_input_max_n"] == 7.25 and s["teacher_wrench_input_max_n"] is None
    report = {
        "summaries": {
            m: {"usb_insertion": summarize([t for t in trials if t.method == m])}
            for m in ("full", "zero_wrench_query", "temporal_teacher")
        }
    }
    audit = input_audit(report)
    assert audit["student_wrench_input_max_n"] == {
        "full": 7.25,
        "zero_wrench_query": 2.0,
        "temporal_teacher": None,
    }
    assert audit["teacher_wrench_input_max_n"] == {
        "full": None,
        "zero_wrench_query": 0.0,
        "temporal_teacher": 9.0,
    }


def test_contact_events():
    t = np.arange(10) / 10
    f = np.array([0, 0, 2, 5, 9, 4, 2, 0.5, 0, 0], float)
    e = contact_events(t, f, 1.0)
    assert e == {"onset_s": 0.2, "peak_s": 0.4, "peak_n": 9.0, "release_s": 0.7}
    assert contact_events(t, np.zeros(10), 1.0)["onset_s"] is None
    assert contact_events(t, np.where(t > 0.5, 5.0, 0.0), 1.0)["release_s"] is None
    # chatter shorter than min_gap_s is not a release
    t = np.arange(100) / 100
    f = np.where((t >= 0.2) & (t < 0.6), 10.0, 0.0)
    f[[30, 31, 45]] = 0.0
    f[25] = 20.0
    e = contact_events(t, f, 1.0, min_gap_s=0.1)
    assert e["onset_s"] == 0.2 and e["peak_s"] == 0.25 and e["release_s"] == 0.6
    assert contact_events(t, f, 1.0, min_gap_s=0.01)["release_s"] == 0.3


# --- statistics -----------------------------------------------------------------------------------


def test_bootstrap_interval_contains_the_mean_and_is_seeded():
    rng = np.random.default_rng(1)
    for n in (5, 20, 100):
        values = rng.normal(10.0, 3.0, n)
        ci = statistics.bootstrap_ci(values, n_boot=1000, seed=3)
        assert (
            ci.estimate == pytest.approx(values.mean())
            and ci.contains(values.mean())
            and ci.low < ci.high
        )
        assert ci.n == n and ci.confidence == 0.95
        assert ci == statistics.bootstrap_ci(values, n_boot=1000, seed=3)
        assert ci != statistics.bootstrap_ci(values, n_boot=1000, seed=4)
    narrow = statistics.bootstrap_ci(rng.normal(0, 1, 400), n_boot=500)
    wide = statistics.bootstrap_ci(rng.normal(0, 1, 10), n_boot=500)
    assert narrow.high - narrow.low < wide.high - wide.low
    success = np.array([1, 0, 1, 1, 0, 1, 0, 1], float)
    ci = statistics.bootstrap_ci(success)
    assert 0.0 <= ci.low <= 5 / 8 <= ci.high <= 1.0
    assert statistics.bootstrap_ci(np.zeros(4), mask=np.zeros(4, bool)) is None
    with pytest.raises(ValueError, match="NaN"):
        statistics.bootstrap_ci([1.0, np.nan])


def test_conditional_and_stratified_intervals():
    peaks = np.array([10.0, 12.0, 50.0, 11.0, 60.0])
    ok = np.array([True, True, False, True, False])
    ci = statistics.bootstrap_ci(peaks, ok, n_boot=500)
    assert (
        ci.estimate == pytest.approx(11.0)
        and ci.n == 3
        and 10.0 <= ci.low <= 11.0 <= ci.high <= 12.0
    )
    a, b = np.array([1.0, 1.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.0, 1.0, 0.0, 1.0])
    ci = statistics.stratified_ci([a, b], n_boot=500)
    assert ci.estimate == pytest.approx((0.75 + 1 / 3) / 2) and ci.contains(ci.estimate)
    ci = statistics.stratified_ci([a, b], [np.zeros(4, bool), np.ones(6, bool)], n_boot=200)
    assert ci.estimate == pytest.approx(1 / 3)  # a group without masked episodes is left out
    d = statistics.paired_difference_ci([1, 1, 1, 0], [0, 1, 0, 0], n_boot=500)
    assert d.estimate == pytest.approx(0.5) and d.contains(0.5)


def test_method_statistics_and_paired_resampling():
    trials = synthetic()
    stats = statistics.method_statistics(trials, n_boot=300, seed=0)
    assert set(stats) == {"full", "temporal_teacher", "reference_only"}
    entry = stats["full"]
    assert set(entry["tasks"]) == {"usb_insertion", "button_pressing"}
    for task, values in entry["tasks"].items():
        rate = summarize([t for t in trials if t.method == "full" and t.task == task])[
            "success_rate"
        ]
        assert values["success_rate"]["estimate"] == pytest.approx(rate)
        assert values["success_rate"]["low"] <= rate <= values["success_rate"]["high"]
    full = [t for t in trials if t.method == "full"]
    assert entry["mean"]["success_rate"]["estimate"] == pytest.approx(task_average(full))
    # identical data under two method names -> identical intervals (the same resamples: paired)
    twin = [TrialResult(**{**t.row(), "method": "twin"}) for t in trials if t.method == "full"]
    again = statistics.method_statistics(trials + twin, n_boot=300, seed=0)
    assert again["twin"] == again["full"]
    diffs = statistics.paired_success_differences(trials, "full", n_boot=200)
    assert set(diffs) == {"temporal_teacher", "reference_only"}


def test_success_intervals_never_collapse_and_paired_comparisons_are_corrected_as_a_family():
    always = [trial("full", seed=s, success=True) for s in range(20)]
    never = [trial("reference_only", seed=s, success=False) for s in range(20)]
    half = [trial("temporal_teacher", seed=s, success=s % 2 == 0) for s in range(20)]
    stats = statistics.method_statistics(always + never + half, n_boot=100)
    ci = stats["full"]["tasks"]["usb_insertion"]["success_rate"]
    assert ci["estimate"] == ci["high"] == 1.0 and ci["low"] < 0.85  # 20/20 is not certainty
    assert stats["reference_only"]["tasks"]["usb_insertion"]["success_rate"]["high"] > 0.15
    diffs = statistics.paired_success_differences(
        always + never + half + [trial("full", seed=99)], "full"
    )
    worst, middle = (
        diffs["reference_only"]["usb_insertion"],
        diffs["temporal_teacher"]["usb_insertion"],
    )
    # wide even at 0 against n
    assert worst["estimate"] == -1.0 and worst["low"] < worst["high"] < -0.75
    assert worst["only_reference"] == 20 and worst["p"] == pytest.approx(2 * 0.5**20)
    assert worst["unpaired"] == 1  # seed 99: full only, counted
    # Holm over the family of two: the smaller p doubled, the larger one at least as large as that
    assert worst["p_holm"] == pytest.approx(2 * worst["p"]) and middle["p_holm"] >= worst["p_holm"]
    assert worst["firm"] and worst["firm_holm"] and middle["firm"] and middle["firm_holm"]
    rows = _table_rows(tables.paired_table(diffs))
    assert rows[0][-2:] == ["p", "p (Holm)"] and any(r[-1].endswith("(firm)") for r in rows[1:])
    with pytest.raises(ValueError, match="share no seed"):
        statistics.paired_success_differences(always + [trial("forcevla", seed=50)], "full")


# --- tables ---------------------------------------------------------------------------------------


def _table_rows(md: str) -> list[list[str]]:
    lines = [line for line in md.splitlines() if line.startswith("|")]
    return [[c.strip() for c in line.strip("|").split("|")] for line in lines]


def test_success_table_has_tasks_and_avg_columns_and_method_rows():
    trials = synthetic()
    rows = _table_rows(tables.success_table(trials))
    assert rows[0] == ["Method", "USB Insertion", "Button Pressing", "Avg.", "Safety stops"]
    names = [r[0] for r in rows[2:]]
    assert names == [
        "Temporal Teacher",
        "ForceDelta-VLA (full)",
        "Reference action only",
    ]  # the paper's order
    full = rows[2 + names.index("ForceDelta-VLA (full)")]
    rates = [
        summarize([t for t in trials if t.method == "full" and t.task == task])["success_rate"]
        for task in ("usb_insertion", "button_pressing")
    ]
    assert full[1:] == [f"{100 * r:.1f}" for r in rates] + [f"{100 * sum(rates) / 2:.1f}", "0/20"]
    assert "10 trials" in tables.success_table(trials)


def test_success_table_groups_tasks_by_platform_with_a_mean_each_and_one_across_all():
    outcomes = {
        "plug_insertion": [1, 0],
        "usb_insertion": [1, 1],
        "drawer_opening": [0, 0],
        "button_pressing": [1, 0],
    }
    trials = [
        trial(
            "full",
            task,
            i,
            bool(s),
            n_arms=2 if task in ("plug_insertion", "drawer_opening") else 1,
        )
        for task, ss in outcomes.items()
        for i, s in enumerate(ss)
    ]
    rows = _table_rows(tables.success_table(trials))
    assert rows[0] == [
        "Method",
        "USB Insertion",
        "Button Pressing",
        "Plug Insertion",
        "Drawer Opening",
        "Single avg.",
        "Biman. avg.",
        "Avg.",
        "Safety stops",
    ]
    assert rows[2][1:] == ["100.0", "50.0", "50.0", "0.0", "75.0", "25.0", "50.0", "0/8"]


def test_safety_stops_are_counted_per_method_and_survive_the_row_round_trip():
    trials = synthetic()
    stopped = [t for t in trials if t.method == "full"][:3]
    for t in stopped:
        t.success, t.failed, t.safety_stop = False, True, True
    assert summarize(trials)["safety_stops"] == 3
    rows = {r[0]: r for r in _table_rows(tables.success_table(trials))[2:]}
    assert rows["ForceDelta-VLA (full)"][-1] == "3/20" and rows["Temporal Teacher"][-1] == "0/20"
    assert (
        "safety_stop" in ROW_FIELDS and TrialResult.from_row(stopped[0].row()).safety_stop is True
    )


def test_ablation_interaction_and_generalization_tables():
    trials = synthetic(methods=("full", "reference_only", "no_force_correction", "single_head"))
    rows = _table_rows(tables.ablation_table(trials))
    assert rows[0] == ["Variant", "Success (%) Single", "Peak force (N) Single"]
    labels = [r[0] for r in rows[2:]]
    assert labels == [
        "*Execution/component ablations*",
        "Reference action only",
        "w/o force correction",
        "**ForceDelta-VLA (full)**",
        "*Supervision/decomposition ablations*",
        "Single combined-correction head",
        "**ForceDelta-VLA (full)**",
    ]
    assert all("±" in r[2] or r[2] in ("-", "") for r in rows[2:])
    assert tables.ablation_table(synthetic(methods=("full", "temporal_teacher"))) == ""
    bim = trials + [trial("full", task="plug_insertion", seed=i, n_arms=2) for i in range(3)]
    assert _table_rows(tables.ablation_table(bim))[0] == [
        "Variant",
        "Success (%) Single",
        "Success (%) Biman.",
        "Peak force (N) Single",
        "Peak force (N) Biman.",
    ]
    assert _table_rows(tables.interaction_table(trials))[0] == [
        "Method",
        "Peak force (N) Single",
        "Completion (s) Single",
    ]
    assert tables.generalization_table(trials) == ""
    unseen = [
        trial(m, env_variant="unseen", seed=i, success=i % 2 == 0)
        for m in ("full", "temporal_teacher")
        for i in range(4)
    ]
    rows = _table_rows(tables.generalization_table(unseen))
    assert rows[0] == ["Method", "Success rate (%)", "Peak force (N)"]
    assert [r[0] for r in rows[2:]] == ["Temporal Teacher", "ForceDelta-VLA (full)"] and rows[2][
        1
    ] == "50.0"


def test_interval_and_latency_tables():
    trials = synthetic()
    stats = statistics.method_statistics(trials, n_boot=100)
    rows = _table_rows(tables.interval_table(stats))
    assert rows[0] == [
        "Method",
        "Task",
        "Success (%)",
        "Peak force (N)",
        "Completion (s)",
        "Peak true force (N)",
    ]
    assert len(rows) == 2 + 3 * 3  # 3 methods x (2 tasks + the mean across tasks)
    lat = [
        trial(m, seed=i, latency=x, study="latency", success=(i + int(10 * x)) % 3 > 0)
        for m in ("full", "temporal_teacher")
        for x in (0.0, 0.1, 0.2)
        for i in range(6)
    ]
    rows = _table_rows(tables.latency_table(lat))
    assert [r[0] for r in rows[2:]] == ["0", "100", "200"] and len(rows[0]) == 5


# --- plots and files ------------------------------------------------------------------------------


def _trace(n=300):
    t = np.arange(n) / 100
    force = np.clip(20 * np.sin(np.pi * (t - 0.8) / 1.2), 0, None) * ((t > 0.8) & (t < 2.0))
    wrench = np.zeros((n, 1, 6))
    wrench[:, 0, 2] = -force + np.random.default_rng(0).normal(0, 0.2, n)
    true = np.zeros((n, 1, 6))
    true[:, 0, 2] = -force
    corr = np.where(t > 0.2, 0.001 + 0.004 * force[:, None] / 20, np.nan)
    return {
        "time": t,
        "wrench": wrench,
        "true_wrench": true,
        "correction_m": corr,
        "force_correction_m": corr * 0.7,
        "delay_correction_m": corr * 0.3,
    }


def test_plots_write_pngs(tmp_path):
    events = plots.plot_trace(
        _trace(), tmp_path / "trace.png", title="button pressing", threshold_n=1.0
    )
    assert (tmp_path / "trace.png").stat().st_size > 10_000
    assert 0.8 < events["onset_s"] < events["peak_s"] < events["release_s"] < 2.0
    lat = [
        trial(m, seed=i, latency=x, study="latency", success=i % 2 == 0, peak=10 + 20 * x)
        for m in ("full", "temporal_teacher")
        for x in (0.0, 0.1, 0.2)
        for i in range(4)
    ]
    curves = latency_curves(lat, n_boot=100, confidence=0.95, seed=0)
    assert curves["full"]["latency_s"] == [0.0, 0.1, 0.2] and curves["full"]["success"] == [
        0.5,
        0.5,
        0.5,
    ]
    path = plots.plot_latency(curves, tmp_path / "latency.png")
    assert path.stat().st_size > 10_000


def test_trials_are_written_as_json_and_csv(tmp_path):
    trials = synthetic(n=3)
    json_path, csv_path = write_trials(tmp_path, trials, {"methods": ["full"]})
    data = json.loads(json_path.read_text())
    assert data["methods"] == ["full"] and len(data["trials"]) == len(trials)
    assert set(data["trials"][0]) == set(ROW_FIELDS)
    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    assert (
        len(rows) == len(trials)
        and rows[0]["method"] == trials[0].method
        and list(rows[0]) == list(ROW_FIELDS)
    )
    assert TrialResult.from_row(data["trials"][0]).row() == trials[0].row()


# --- end to end (trains the smoke pipeline: minutes) ----------------------------------------------


@pytest.mark.slow
def test_fdl_eval_end_to_end_on_the_smoke_profile(tmp_path, capsys):
    from fdl.cli import main
    from fdl.evaluate import run_trials

    root, data, out = tmp_path / "runs", tmp_path / "data", tmp_path / "eval"
    args = [
        "eval",
        "smoke",
        f"run.root={root}",
        f"data.root={data}",
        "deploy.time_limit_s=2.0",
        "--methods",
        "full",
        "temporal_teacher",
        "reference_only",
        "--trials",
        "2",
        "--out",
        str(out),
        "--videos",
        "1",
    ]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (
        summary["methods"] == ["full", "temporal_teacher", "reference_only"]
        and summary["trials_per_task"] == 2
    )
    rows = json.loads((out / "trials.json").read_text())["trials"]
    assert len(rows) == 6 and {r["seed"] for r in rows} == {103000, 103001}
    assert all(r["duration_s"] <= 2.0 + 1e-9 for r in rows)
    for name in (
        "trials.csv",
        "summary.json",
        "tables.md",
        "plots/trace_full.png",
        "videos/full-usb_insertion-103000.gif",
    ):
        assert (out / name).is_file(), name
    assert list((out / "tb").iterdir())
    # the summary records its environment and names no directory of this machine
    report = json.loads((out / "summary.json").read_text())
    env = report["environment"]
    assert (
        env["batch"] == 16 and env["packages"]["torch"] == torch.__version__ and env["cpu"]["model"]
    )
    assert env["lock"]["sha256"] and env["lock"]["mismatches"] == []
    assert str(tmp_path) not in (out / "summary.json").read_text()
    assert report["files"]["summary"] == os.path.relpath(out / "summary.json", root)
    # the worker count does not change the outcome or the trace of a trial at a given batch width
    cfg = compose(["smoke"], [f"run.root={root}", f"data.root={data}", "deploy.time_limit_s=1.0"])
    methods = ["full", "temporal_teacher"]
    strip = lambda r: {k: v for k, v in r.row().items() if k != "wall_s"}  # noqa: E731
    for batch in (1, 2):
        one = run_trials(cfg, methods, 3, workers=1, progress=False, batch=batch, traces=3)
        two = run_trials(cfg, methods, 3, workers=2, progress=False, batch=batch, traces=3)
        assert [strip(r) for r in one] == [strip(r) for r in two], batch
        for a, b in zip(one, two, strict=True):
            for key, value in a.trace.items():
                np.testing.assert_array_equal(
                    b.trace[key], value, err_msg=f"{a.method} {a.seed} {key}"
                )


def test_the_test_and_validation_seeds_and_the_demonstration_seeds_are_disjoint(tmp_path):
    from fdl.evaluate.rollouts import SPLIT_OFFSETS

    assert set(SPLIT_OFFSETS) == {"test", "validation"}
    cfg = compose(["smoke"], [f"data.root={tmp_path}"])
    demos = set(
        range(int(cfg.data.collect_seed), int(cfg.data.collect_seed) + int(cfg.data.episodes))
    )
    splits = {
        split: {
            s
            for task in TASKS
            for s in eval_seeds(compose(["smoke"], [f"deploy.seed_split={split}"]), task, 1000)
        }
        for split in SPLIT_OFFSETS
    }
    # no collision between tasks
    assert len(splits["test"]) == len(splits["validation"]) == 1000 * len(TASKS)
    assert (
        not splits["test"] & splits["validation"]
        and not (splits["test"] | splits["validation"]) & demos
    )
    assert eval_seeds(compose(["smoke"], ["deploy.seed_split=validation"]), "usb_insertion", 2) == [
        153000,
        153001,
    ]
    with pytest.raises(ConfigError, match="seed_split"):
        compose(["smoke"], ["deploy.seed_split=train"])


def test_peak_force_is_compared_over_the_seeds_both_methods_succeed_in():
    full = [trial("full", seed=s, success=s < 16, peak=10.0 + 0.01 * s) for s in range(20)]
    harder = [
        trial("temporal_teacher", seed=s, success=s % 2 == 0, peak=12.0 + 0.02 * s)
        for s in range(20)
    ]
    never = [trial("reference_only", seed=s, success=False) for s in range(20)]
    diffs = statistics.paired_peak_force_differences(full + harder + never, "full", n_boot=500)
    entry = diffs["temporal_teacher"]["usb_insertion"]
    # even seeds below 16 pair; the other 12 are counted
    assert entry["n"] == 8 and entry["unpaired"] == 12
    assert entry["estimate"] == pytest.approx(np.mean([2.0 + 0.01 * s for s in range(0, 16, 2)]))
    # a family of one
    assert entry["low"] > 1.9 and entry["p"] < 0.01 and entry["p_holm"] == entry["p"]
    assert diffs["reference_only"]["usb_insertion"] == {"n": 0, "unpaired": 20, "confidence": 0.95}
    rows = _table_rows(tables.paired_table(diffs, "peak_force"))
    assert (
        rows[0][2] == "Δ peak force (N)"
        and ["Reference action only", "USB Insertion", "", "", "0", "", ""] in rows
    )


def test_run_costs_keep_every_stage_of_a_chain_whose_runs_share_one_name(tmp_path):
    from fdl import runs
    from fdl.evaluate.pipeline import run_costs

    cfg = compose(["smoke"], [f"run.root={tmp_path}"])
    for stage, seconds in (("stage1", 30.0), ("stage2", 20.0), ("stage3", 10.0)):
        runs.write_json_atomic(
            runs.run_dir(cfg, stage) / "timing.json", {"setup_s": 1.0, "train_s": seconds}
        )
    costs = run_costs(cfg, ["full", "temporal_teacher"])
    assert sorted(c["stage"] for c in costs.values()) == ["stage1", "stage2", "stage3"]
    assert sum(c["train_s"] for c in costs.values()) == 60.0
