"""Committed records and the report built from them (fdl.evaluate.records, fdl.evaluate.report,
`fdl report`): a record holds every trial of its cell and names where it came from; RESULTS.md's
blocks are what the records give, prose outside them is kept; the comparisons are paired by
evaluation seed and corrected over the table. The trials of the evaluations are synthetic (the
rollouts are tested elsewhere); what is tested is what the records and the report do with them."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf
from test_evaluate_resume import Trials, placeholder_runs

import fdl.evaluate.pipeline as evaluation
from fdl.cli import main
from fdl.config import compose
from fdl.evaluate import costs, figures, proportions, records, report
from fdl.evaluate.metrics import TrialResult
from fdl.evaluate.records import Record

METHODS = ["temporal_teacher", "full"]


@pytest.fixture
def evaluated(tmp_path, monkeypatch):
    """A finished evaluation of two methods, 6 paired trials each, under tmp_path/e."""
    cfg = compose(
        ["smoke"], [f"run.root={tmp_path}/runs", f"data.root={tmp_path}/data", "deploy.batch=4"]
    )
    placeholder_runs(cfg, METHODS)
    monkeypatch.setattr(evaluation, "ensure_methods", lambda *args, **kwargs: [])
    monkeypatch.setattr(evaluation, "run_jobs", Trials())
    evaluation.evaluate(
        cfg, METHODS, trials=6, out=tmp_path / "e", traces=0, progress=False, train=False
    )
    return tmp_path


def test_a_record_holds_every_trial_of_its_cell_and_where_it_came_from(evaluated):
    paths = records.write(
        evaluated / "e", "table2", evaluated / "results", command="fdl eval smoke"
    )
    assert sorted(p.relative_to(evaluated / "results").as_posix() for p in paths) == [
        "table2/usb_insertion/full-seed0.json",
        "table2/usb_insertion/temporal_teacher-seed0.json",
    ]
    rows = json.loads((evaluated / "e" / "trials.json").read_text())["trials"]
    found = {r.method: r for r in records.load(evaluated / "results")}
    for method, record in found.items():
        mine = [
            {k: v for k, v in row.items() if k not in records.LEFT_OUT}
            for row in rows
            if row["method"] == method
        ]
        assert record.as_json()["trials"] == mine  # every per-trial field, in trial order
        assert record.seeds == tuple(sorted(row["seed"] for row in mine))
        assert (record.model_seed, record.profile, record.seed_split, record.command) == (
            0,
            "smoke",
            "test",
            "fdl eval smoke",
        )
        assert record.environment["lock"]["sha256"] and record.environment["cpu"]["model"]
    assert found["full"].config_sha256 == found["temporal_teacher"].config_sha256


def test_the_config_digest_ignores_where_runs_and_data_live():
    def digest(*overrides):
        return records.config_digest(
            OmegaConf.to_container(compose(["smoke"], list(overrides)), resolve=True)
        )

    here = digest("run.root=/a/runs", "data.root=/a/data")
    assert (
        here
        == digest("run.root=/b/runs", "data.root=/b/data")
        != digest("run.root=/a/runs", "run.seed=1")
    )


def test_a_record_that_does_not_validate_is_refused_by_name(evaluated):
    root = evaluated / "results"
    records.write(evaluated / "e", "table2", root)
    path = root / "table2" / "usb_insertion" / "full-seed0.json"
    payload = json.loads(path.read_text())
    moved = root / "table2" / "usb_insertion" / "full-seed1.json"
    path.rename(moved)
    with pytest.raises(
        ValueError, match=r"full-seed1.json: its cell belongs at table2/usb_insertion/full-seed0"
    ):
        records.load(root)
    moved.write_text(json.dumps({**payload, "trials": payload["trials"][:-1]}))
    with pytest.raises(
        ValueError, match="full-seed1.json: its trials must be the task's and method's"
    ):
        records.load(root)
    moved.write_text(json.dumps({k: v for k, v in payload.items() if k != "environment"}))
    with pytest.raises(ValueError, match=r"missing fields \['environment'\]"):
        records.load(root)
    with pytest.raises(FileNotFoundError, match="not a finished evaluation"):
        records.write(evaluated / "nowhere", "table2", root)
    with pytest.raises(ValueError, match="unknown table 'table9'"):
        records.write(evaluated / "e", "table9", root)


def _trial(method, task, seed, success, force=5.0, latency=0.0):
    return TrialResult(
        method,
        task,
        "default",
        1,
        seed,
        seed % 1000,
        latency,
        success=success,
        failed=False,
        completion_s=2.0 if success else None,
        peak_force_n=force,
        duration_s=3.0,
        reference_queries=4,
        student_queries=0,
        student_fraction=0.0,
        wall_s=0.1,
        peak_true_force_n=force + 1.0,
    )


def _record(method, task, outcomes, model_seed=0, table="table2", forces=None, latency_ms=0):
    base = 1000 * ["usb_insertion", "plug_insertion"].index(task)
    trials = tuple(
        _trial(
            method, task, base + i, bool(s), (forces or [5.0] * len(outcomes))[i], latency_ms / 1000
        )
        for i, s in enumerate(outcomes)
    )
    return Record(
        table,
        task,
        method,
        model_seed,
        latency_ms,
        "default",
        "small",
        "test",
        tuple(t.seed for t in trials),
        "0" * 64,
        None,
        {},
        trials,
    )


def test_means_span_every_task_and_each_platform_of_two_or_more_tasks():
    four = {"usb_insertion": 1, "plug_insertion": 2, "drawer_opening": 2, "object_flipping": 1}
    assert report.mean_groups(four) == {
        "mean": sorted(four),
        "mean single-arm": ["object_flipping", "usb_insertion"],
        "mean bimanual": ["drawer_opening", "plug_insertion"],
    }
    one_bimanual = {"usb_insertion": 1, "object_flipping": 1, "plug_insertion": 2}
    assert report.mean_groups(one_bimanual) == {  # the bimanual mean would be plug_insertion
        "mean": sorted(one_bimanual),
        "mean single-arm": ["object_flipping", "usb_insertion"],
    }
    assert report.mean_groups({"usb_insertion": 1, "plug_insertion": 1}) == {
        "mean": ["plug_insertion", "usb_insertion"]
    }
    assert report.mean_groups({"usb_insertion": 1}) == {}


def test_a_method_recorded_at_another_model_seed_only_gets_its_rows():
    found = [
        _record(m, task, [1, 0, 1, 1], model_seed=seed)
        for task in ("usb_insertion", "plug_insertion")
        for m, seed in (("full", 0), ("full", 1), ("temporal_teacher", 0), ("a2c2", 1))
    ]
    text = report.blocks(found)["table2"]
    assert "A2C2 (correction head without force) | 1 (single seed)" in text
    assert "Mean over the tasks" in text


def test_comparisons_are_paired_by_seed_and_corrected_over_the_whole_table():
    full = [1] * 12 + [0] * 8
    teacher = [0] * 8 + [1] * 4 + [0] * 8  # 8 seeds only ForceDelta succeeds in, none the other way
    vla = [1] * 10 + [0] * 2 + [1] * 2 + [0] * 6  # 2 seeds each way
    found = [
        _record("full", "usb_insertion", full),
        _record("temporal_teacher", "usb_insertion", teacher),
        _record("no_force_vla", "usb_insertion", vla),
        _record("full", "plug_insertion", full),
        _record("temporal_teacher", "plug_insertion", teacher),
    ]
    c = report.compare(found, "table2", across_tasks=True)
    usb = c.success[("usb_insertion", 0, 0, "temporal_teacher")]
    assert (usb["only_method"], usb["only_reference"], usb["n"]) == (0, 8, 20) and usb[
        "estimate"
    ] == pytest.approx(-0.4)
    assert usb["p"] == pytest.approx(proportions.mcnemar_p(0, 8))
    assert (usb["low"], usb["high"]) == pytest.approx(proportions.newcombe_paired(4, 0, 8, 8))
    # the mean over the two tasks pools the pairs of both tasks; the vla ran on one
    # task, so no mean of it
    mean = c.success[("mean", 0, 0, "temporal_teacher")]
    assert (mean["n"], mean["only_reference"]) == (40, 16) and (
        "mean",
        0,
        0,
        "no_force_vla",
    ) not in c.success
    family = list(c.success.values())
    assert len(family) == 4  # usb x 2 methods, plug x 1, the mean x 1
    assert [e["p_holm"] for e in family] == pytest.approx(
        proportions.holm([e["p"] for e in family])
    )
    assert c.pooled == {}  # one model seed


def test_peak_force_is_compared_over_the_seeds_both_succeed_in():
    full = _record("full", "usb_insertion", [1, 1, 1, 0, 1], forces=[4.0, 5.0, 6.0, 9.0, 7.0])
    other = _record("forcevla", "usb_insertion", [1, 0, 1, 1, 1], forces=[6.0, 1.0, 9.0, 2.0, 8.0])
    entry = report.compare([full, other], "table2").force[("usb_insertion", 0, 0, "forcevla")]
    assert (entry["n"], entry["unpaired"]) == (
        3,
        2,
    )  # seeds 0, 2, 4 both succeed in; 1 and 3 named, not dropped
    assert entry["estimate"] == pytest.approx(np.mean([2.0, 3.0, 1.0]))


def test_model_seeds_pool_as_a_level_and_a_single_seed_says_so():
    rng = np.random.default_rng(0)
    found = []
    for seed in (0, 1):
        found += [
            _record("full", "usb_insertion", rng.random(20) < 0.7, seed),
            _record("temporal_teacher", "usb_insertion", rng.random(20) < 0.4, seed),
        ]
    found.append(_record("forcevla", "usb_insertion", rng.random(20) < 0.4, 0))
    c = report.compare(found, "table2")
    pooled = c.pooled[("usb_insertion", 0, "temporal_teacher")]
    per_seed = [c.success[("usb_insertion", 0, s, "temporal_teacher")]["estimate"] for s in (0, 1)]
    assert pooled["seeds"] == [0, 1] and pooled["estimate"] == pytest.approx(np.mean(per_seed))
    assert (
        pooled["low_corrected"]
        <= pooled["low"]
        <= pooled["estimate"]
        <= pooled["high"]
        <= pooled["high_corrected"]
    )
    text = report.blocks(found)["table2"]
    # forcevla ran on model seed 0 only
    assert "0+1 (two-stage)" in text and "0 (single seed)" in text
    assert (
        text.count("Temporal Teacher | 0 |") == 1
        and "Temporal Teacher | 0 (single seed)" not in text
    )


ZERO_DIGEST = {"config_sha256": "0" * 64}  # _record's


def test_only_records_of_forcedeltas_config_are_compared_with_it():
    """A record of another config digest (another recipe, say) keeps its rate, is marked, and
    enters no comparison, no correction family, no pooled row and no mean; the latency block
    compares a method's latencies only within the config of its +0 ms record."""
    full = [1] * 12 + [0] * 8
    teacher = [0] * 8 + [1] * 4 + [0] * 8
    found = []
    for seed in (0, 1):
        for task in ("usb_insertion", "plug_insertion"):
            found += [
                _record("full", task, full, seed),
                _record("temporal_teacher", task, teacher, seed),
            ]
    other = replace(found[1], config_sha256="1" * 64)  # usb_insertion, seed 0
    mixed = [other if r is found[1] else r for r in found]
    c = report.compare(mixed, "table2", across_tasks=True)
    assert ("usb_insertion", 0, 0, "temporal_teacher") not in c.success
    assert ("usb_insertion", 0, 1, "temporal_teacher") in c.success
    assert ("mean", 0, 0, "temporal_teacher") not in c.success  # one of its tasks is unpaired
    assert ("usb_insertion", 0, "temporal_teacher") not in c.pooled  # one seed left
    assert ("plug_insertion", 0, "temporal_teacher") in c.pooled
    same = report.compare(found, "table2", across_tasks=True)
    assert len(c.success) == len(same.success) - 2
    text = report.blocks(mixed)["table2"]
    assert "| Temporal Teacher | 0 (other config) | 20 [" in text
    assert "| Temporal Teacher | 1 | 20 [" in text
    assert "(other config)" not in report.blocks(found)["table2"]
    assert (
        report.summary(mixed)["table2"]["usb_insertion"]["temporal_teacher"]["per_seed"]["0"][
            "config_sha256"
        ]
        == "1" * 64
    )
    latency = [
        _record("full", "usb_insertion", [1, 1, 1, 1, 0], table="latency", latency_ms=0),
        replace(
            _record("full", "usb_insertion", [1, 0, 0, 0, 0], table="latency", latency_ms=200),
            config_sha256="1" * 64,
        ),
    ]
    assert report.latency_loss_block(latency) == ""


def test_the_json_summary_has_the_documented_shape():
    found = [
        _record("full", "usb_insertion", [1, 0, 1]),
        _record("full", "usb_insertion", [1, 1, 1], 1),
        _record(
            "full", "plug_insertion", [0, 1], table="latency", latency_ms=100, forces=[3.0, 4.0]
        ),
    ]
    out = report.summary(found)
    assert out == {
        "records": 3,
        "table4": {},
        "unseen": {},
        "table2": {
            "usb_insertion": {
                "full": {
                    "per_seed": {
                        "0": {"trials": 3, "successes": 2, "peak_force_n": 5.0, **ZERO_DIGEST},
                        "1": {"trials": 3, "successes": 3, "peak_force_n": 5.0, **ZERO_DIGEST},
                    }
                }
            }
        },
        "latency": {
            "plug_insertion": {
                "full": {
                    "100": {
                        "per_seed": {
                            "0": {"trials": 2, "successes": 1, "peak_force_n": 4.0, **ZERO_DIGEST}
                        }
                    }
                }
            }
        },
    }


def test_fdl_report_rewrites_only_its_blocks_and_check_fails_until_it_has(evaluated, capsys):
    results, doc = evaluated / "results", evaluated / "RESULTS.md"
    assert (
        main(
            [
                "report",
                "--add",
                str(evaluated / "e"),
                "--table",
                "table2",
                "--results",
                str(results),
                "--out",
                str(doc),
            ]
        )
        == 0
    )
    text = doc.read_text()
    assert (
        "<!-- fdl report: table2 begin -->" in text and "Temporal Teacher | 0 (single seed)" in text
    )
    prose = "# Results\n\nProse a reader wrote.\n\n"
    doc.write_text(prose + text)
    assert main(["report", "--check", "--results", str(results), "--out", str(doc)]) == 0
    record = results / "table2" / "usb_insertion" / "full-seed0.json"
    payload = json.loads(record.read_text())
    first = next(t for t in payload["trials"] if t["success"])
    first["success"] = False  # a success edited into a failure
    record.write_text(json.dumps(payload))
    assert main(["report", "--check", "--results", str(results), "--out", str(doc)]) == 1
    assert "is not what the 2 records" in capsys.readouterr().out
    assert main(["report", "--json", "--results", str(results), "--out", str(doc)]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["table2"]["usb_insertion"]["full"]["per_seed"]["0"]["successes"] == sum(
        t["success"] for t in payload["trials"]
    )
    assert doc.read_text().startswith(prose)  # the prose kept, the blocks rewritten
    assert main(["report", "--check", "--results", str(results), "--out", str(doc)]) == 0


def test_results_md_and_the_costs_in_benchmarks_md_are_what_the_committed_records_give():
    root = Path(__file__).resolve().parents[1]
    found = records.load(root / "results")
    for name, made in (
        ("RESULTS.md", report.blocks(found)),
        ("BENCHMARKS.md", {"costs": costs.costs_block(found)}),
    ):
        text = (root / name).read_text()
        assert report.render(text, made) == text, f"run fdl report (make report): {name}"


def test_the_costs_count_each_run_once_and_share_an_evaluations_rollouts(evaluated):
    (found,) = [records.from_evaluation(evaluated / "e", "table2")]
    run_costs = {"usb_insertion": {"r1": {"stage": "stage1", "setup_s": 1800.0, "train_s": 1800.0}}}
    timing = {"eval_s": 1800.0, "workers": 2, "train_s": 3600.0, "runs": run_costs}
    timed = [replace(r, timing=timing) for r in found]
    other = [replace(r, command="another", timing=timing) for r in found]  # the same run, reused
    text = costs.costs_block(timed + other)
    assert "| table2 | smoke | 2 | 4 | 24 | 2.00 | 2.00 |" in text  # 1 core-h of rollouts each
    assert "| stage1 | 1 | 1.00 |" in text
    # one command (fdl paper) evaluating two tables of a task and seed made two evaluations
    latency = [replace(r, table="latency", timing=timing) for r in found]
    assert len(costs.evaluations(timed + latency)) == 2
    assert "| latency | smoke | 1 | 2 | 12 | 1.00 | 1.00 |" in costs.costs_block(timed + latency)


def test_fdl_eval_record_writes_the_cells_of_its_evaluation_with_its_command(
    tmp_path, monkeypatch, capsys
):
    cfg = compose(
        ["smoke"], [f"run.root={tmp_path}/runs", f"data.root={tmp_path}/data", "deploy.batch=4"]
    )
    placeholder_runs(cfg, METHODS)
    monkeypatch.setattr(evaluation, "ensure_methods", lambda *args, **kwargs: [])
    monkeypatch.setattr(evaluation, "run_jobs", Trials())
    argv = [
        "eval",
        "smoke",
        f"run.root={tmp_path}/runs",
        f"data.root={tmp_path}/data",
        "deploy.batch=4",
        "--methods",
        *METHODS,
        "--trials",
        "6",
        "--traces",
        "0",
        "--out",
        str(tmp_path / "e"),
        "--record",
        "table2",
        "--results",
        str(tmp_path / "results"),
    ]
    assert main(argv) == 0
    assert capsys.readouterr().out.count("recorded ") == 2
    found = records.load(tmp_path / "results")
    assert {r.method for r in found} == set(METHODS) and {r.command for r in found} == {
        records.portable_command("fdl " + " ".join(argv))
    }


def test_a_recorded_command_names_no_directory_of_the_machine():
    command = "fdl eval small run.root=/srv/x/runs data.root=data trainer.threads=1 --trials 20"
    assert records.portable_command(command) == (
        "fdl eval small data.root=data trainer.threads=1 --trials 20"
    )


def test_the_latency_loss_is_each_methods_paired_change_from_zero_added_latency():
    found = [
        _record("full", "usb_insertion", [1, 1, 1, 1, 0], table="latency", latency_ms=0),
        _record("full", "usb_insertion", [1, 0, 0, 0, 0], table="latency", latency_ms=200),
    ]
    text = report.latency_loss_block(found)
    row = next(line for line in text.splitlines() if line.startswith("| ForceDelta"))
    assert "| 80 / 20 | +200 ms | -60 [" in row  # 3 of the 4 successes at +0 ms lost, none gained
    assert report.latency_loss_block(found[1:]) == ""  # no +0 ms to compare with


def test_fig4_is_the_mean_over_model_seeds_with_the_seeds_range_as_its_band(tmp_path):
    found = [
        _record("full", "usb_insertion", [1, 1, 1, 0], 0, "latency", [4.0, 6.0, 8.0, 1.0]),
        _record("full", "usb_insertion", [1, 0, 0, 0], 1, "latency", [10.0, 1.0, 1.0, 1.0]),
        _record("full", "usb_insertion", [0, 0, 0, 0], 0, "latency", latency_ms=200),
        _record("full", "usb_insertion", [1, 1, 0, 0], 0, "table2"),  # not the latency study
    ]
    curve = figures.latency_curves(report.summary(found), "usb_insertion")["full"]
    assert curve["latency_s"] == [0.0, 0.2] and curve["seeds"] == [2, 1]
    assert curve["success"] == [pytest.approx(0.5), 0.0]
    assert curve["success_ci"] == [(0.25, 0.75), None]  # a single seed has no band
    # each seed's mean over its successes (6 N and 10 N), then their mean
    assert curve["peak_force_n"] == [pytest.approx(8.0), None]
    assert curve["peak_ci"] == [(6.0, 10.0), None]
    assert [p.name for p in figures.write_figures(found, tmp_path)] == ["fig4-usb_insertion.png"]
