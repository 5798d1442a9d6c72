"""The tables of record as cells (fdl.paper, `fdl paper`): a computed cell is done on the next plan,
a record made with another config, code or library version is stale and computed again, and a rerun
computes nothing that is current. The trials are synthetic (rollouts are tested elsewhere); what is
tested is the planning."""

import json
from dataclasses import replace

import pytest
from test_evaluate_resume import Trials, placeholder_runs

import fdl.evaluate.pipeline as evaluation
import fdl.paper as paper
from fdl import provenance
from fdl.cli import main
from fdl.evaluate import records
from fdl.provenance import code_digest

METHODS = ("temporal_teacher", "full")


@pytest.fixture
def tables(tmp_path, monkeypatch):
    """fdl paper's table2 on usb_insertion, two methods, synthetic trials; returns its argv."""
    monkeypatch.setitem(paper.TABLE_METHODS, "table2", METHODS)
    roots = [f"run.root={tmp_path}/runs", f"data.root={tmp_path}/data", "deploy.batch=4"]
    placeholder_runs(paper.group_config("table2", "usb_insertion", 0, "smoke", roots), METHODS)
    monkeypatch.setattr(evaluation, "ensure_methods", lambda *args, **kwargs: [])
    monkeypatch.setattr(evaluation, "run_jobs", Trials())
    argv = ["paper", "smoke", *roots, "--tables", "table2", "--tasks", "usb_insertion"]
    return [*argv, "--seeds", "0", "--trials", "4", "--results", str(tmp_path / "results")]


def _summary(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_computed_cells_are_done_and_a_rerun_computes_nothing(tables, capsys):
    assert main(tables) == 0
    first = _summary(capsys)
    assert (first["missing"], first["recorded"]) == (2, 2)
    found = records.load(tables[-1])
    assert {r.method for r in found} == set(METHODS)
    assert all(r.environment["code"] == code_digest() for r in found)
    assert main(tables) == 0
    again = _summary(capsys)
    assert (again["done"], again["recorded"], again["estimate"]["cells"]) == (2, 0, 0)


def test_a_record_of_other_inputs_is_stale_and_names_what_differs(tables, capsys, monkeypatch):
    assert main(tables) == 0
    capsys.readouterr()
    assert main([*tables[:5], "deploy.clip_translation_mm=3.0", *tables[5:], "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "stale (config differ): temporal_teacher full" in out
    monkeypatch.setattr(provenance, "code_digest", lambda: {"sha256": "0" * 64, "modules": 1})
    assert main([*tables, "--dry-run"]) == 0
    assert "stale (code differ)" in capsys.readouterr().out
    assert main([*tables, "--keep-stale"]) == 0  # keeps the stale records: nothing to compute
    assert _summary(capsys)["recorded"] == 0


def test_the_planned_config_digest_is_the_one_the_evaluation_records(tables, tmp_path, capsys):
    assert main(tables) == 0
    roots = tables[2:5]
    cfg = paper.group_config("table2", "usb_insertion", 0, "smoke", roots)
    code = code_digest()["sha256"]
    packages = {n: provenance.version(n) for n in provenance.PACKAGES}
    inputs = paper.current_inputs(cfg, 4, code, packages)
    assert all(not paper.differences(r, inputs) for r in records.load(tables[-1]))


def test_the_code_digest_ignores_comments_docstrings_and_layout(tmp_path):
    for package in ("fdl", "sim"):
        (tmp_path / package).mkdir()
    module = tmp_path / "fdl" / "m.py"
    module.write_text('def f(x):\n    """Twice x."""\n    return 2 * x\n')
    before = code_digest(tmp_path)
    module.write_text(
        'def f(x):  # doubles\n    """Two times x,\n    longer."""\n    return (2 *\n x)\n'
    )
    assert code_digest(tmp_path) == before
    module.write_text("def f(x):\n    return 3 * x\n")
    assert code_digest(tmp_path) != before
    (tmp_path / "fdl" / "commands").mkdir()
    (tmp_path / "fdl" / "commands" / "c.py").write_text("X = 1\n")  # the command line: no trial
    assert code_digest(tmp_path)["modules"] == 1


def test_the_estimate_shares_an_evaluations_rollout_time_among_its_trials(tables, capsys):
    assert main(tables) == 0
    found = records.load(tables[-1])  # one evaluation: 4 trials of each method

    def timed(timing, walls):
        return [
            replace(
                r, timing=timing, trials=tuple(replace(t, wall_s=walls[r.method]) for t in r.trials)
            )
            for r in found
        ]

    walls = {"temporal_teacher": 1.0, "full": 3.0}  # the batch overlaps them: 16 s of wall times
    cells = [paper.Cell("table2", "plug_insertion", m, 0, 0, "missing") for m in METHODS]
    cost = paper.estimate(cells, timed({"eval_s": 4.0, "workers": 2}, walls), "smoke", 10)
    assert (cost["rollout_core_s"], cost["training_core_s"]) == (10 * 0.5 + 10 * 1.5, 0)
    untimed = paper.estimate(cells, timed(None, walls), "smoke", 10)  # wall times as an upper bound
    assert untimed["rollout_core_s"] == 40
    assert paper.estimate(cells, found, "small")["unknown"] == sorted(METHODS)


def test_the_training_estimate_counts_each_run_to_train_once_at_its_kinds_recorded_cost(tables):
    assert main(tables) == 0
    [record, *_] = records.load(tables[-1])
    timing = {  # usb_insertion's evaluation timed its teacher's stage 1 and ForceDelta's stage 3
        "eval_s": 4.0,
        "workers": 2,
        "runs": {
            "usb_insertion": {
                "stage1/usb_insertion-default-smoke-full": {
                    "stage": "stage1",
                    "setup_s": 10.0,
                    "train_s": 90.0,
                },
                # a record made before the key named the stage
                "usb_insertion-default-smoke-full": {
                    "stage": "stage3",
                    "setup_s": 5.0,
                    "train_s": 25.0,
                },
            }
        },
    }
    timed = [replace(record, timing=timing)]
    chain = (
        "stage3/plug_insertion-default-smoke-full-seed1",
        "stage2/plug_insertion-default-smoke-full-seed1",
        "stage1/plug_insertion-default-smoke-full-seed1",
    )
    cells = [  # two cells share the unfinished teacher; stage 2 was never timed
        paper.Cell("table2", "plug_insertion", "temporal_teacher", 1, 0, "missing", (), chain[2:]),
        paper.Cell("table2", "plug_insertion", "full", 1, 0, "missing", (), chain),
    ]
    cost = paper.estimate(cells, timed, "smoke")
    # stage 1 and stage 3 at usb_insertion's cost of their kind (no plug_insertion run was timed)
    assert (cost["runs_to_train"], cost["training_core_s"]) == (3, 100 + 30)
    assert cost["untimed"] == ["stage2/default-smoke-full"]
    assert paper.run_kind("plug_insertion", chain[0]) == "stage3/default-smoke-full"


def test_a_cell_trains_the_unfinished_runs_of_its_methods_chain(tables, tmp_path):
    cfg = paper.group_config("table2", "plug_insertion", 0, "smoke", [f"run.root={tmp_path}/r"])
    assert paper.unfinished_runs(cfg, "full") == (
        "stage3/plug_insertion-default-smoke-full",
        "stage2/plug_insertion-default-smoke-full",
        "stage1/plug_insertion-default-smoke-full",
    )
    assert paper.unfinished_runs(cfg, "temporal_teacher") == (
        "stage1/plug_insertion-default-smoke-full",
    )


def test_an_unknown_table_is_refused_by_name():
    with pytest.raises(ValueError, match="table3.*choose from"):
        paper.plan(["table3"], "smoke", seeds=[0])


def test_every_table_lists_methods_of_the_methods_table_and_tasks_of_the_simulator():
    from fdl.methods import METHODS
    from sim import TASKS

    for table in paper.TABLES:
        assert set(paper.TABLE_METHODS[table]) <= set(METHODS)
        assert set(paper.TABLE_TASKS[table]) <= set(TASKS)


def test_a_latency_group_computes_only_the_methods_whose_cells_are_not_done(tmp_path, monkeypatch):
    monkeypatch.setitem(paper.TABLE_METHODS, "latency", METHODS)
    roots = [f"run.root={tmp_path}/runs", f"data.root={tmp_path}/data", "deploy.batch=4"]
    roots.append("deploy.latency_study_s=[0.0,0.1]")
    placeholder_runs(paper.group_config("latency", "usb_insertion", 0, "smoke", roots), METHODS)
    monkeypatch.setattr(evaluation, "ensure_methods", lambda *args, **kwargs: [])
    monkeypatch.setattr(evaluation, "trained_cache_age", lambda ckpt: None)  # placeholder weights
    trials = Trials()
    monkeypatch.setattr(evaluation, "run_jobs", trials)
    argv = ["paper", "smoke", *roots, "--tables", "latency", "--tasks", "usb_insertion"]
    argv += ["--seeds", "0", "--trials", "3", "--results", str(tmp_path / "results")]
    assert main(argv) == 0
    found = {(r.method, r.additional_latency_ms) for r in records.load(tmp_path / "results")}
    assert found == {(m, ms) for m in METHODS for ms in (0, 100)}
    for path in (tmp_path / "results" / "latency").rglob("full-*.json"):
        path.unlink()
    trials.calls.clear()
    assert main(argv) == 0
    assert {m for call in trials.calls for m, _ in call} == {"full"}
