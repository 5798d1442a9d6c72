"""The ablation matrix (fdl.ablation_matrix): expansion from the overlay folders, classification,
dry run, resumable cells."""

import json
import shutil
from pathlib import Path

import pytest

from fdl import runs
from fdl.config import ConfigError, compose, config_dir

EXECUTION = {
    "reference_only",
    "no_force_correction",
    "no_delay_correction",
    "zeroed_correction_input",
    "shuffled_correction_input",
    "temporal_teacher",
    "rtc",
}
TASK = "usb_insertion"


def _overrides(tmp_path) -> list[str]:
    return [f"run.root={tmp_path / 'runs'}", f"data.root={tmp_path / 'data'}"]


def _cfg(tmp_path):
    return compose(["smoke"], _overrides(tmp_path))


def _overlays(folder: str) -> set[str]:
    return {p.stem for p in (config_dir() / folder).glob("*.yaml")}


def test_expansion_lists_every_overlay_and_the_execution_variants_classified(tmp_path):
    from fdl.ablation_matrix import expand

    matrix = {v.name: v for v in expand(_cfg(tmp_path))}
    ablations, baselines = _overlays("ablations"), _overlays("baselines")
    assert ablations and baselines
    assert set(matrix) == {"full"} | ablations | baselines | EXECUTION
    assert (
        next(iter(matrix)) == "full"
        and matrix["full"].kind == "full"
        and matrix["full"].deploy_stage == "stage3"
    )
    for name in ablations:  # supervision ablations: a new student on the full teacher
        v = matrix[name]
        assert (v.kind, v.retrain, v.deploy_stage, v.label) == (
            "retrain",
            "stage3",
            "stage3",
            "retrain stage3",
        ), name
        assert v.overlay == f"ablations/{name}.yaml" and v.group == "ablation"
    for name in baselines - {"a2c2"}:  # other teacher families, executed directly
        v = matrix[name]
        assert (v.kind, v.retrain, v.deploy_stage, v.label) == (
            "retrain",
            "stage1",
            "stage1",
            "retrain stage1",
        ), name
        assert v.overlay == f"baselines/{name}.yaml" and v.group == "main"
    v = matrix[
        "a2c2"
    ]  # a new correction head on the full teacher: a stage-3 run of its own, in Table II
    assert (v.kind, v.retrain, v.deploy_stage, v.group) == ("retrain", "stage3", "stage3", "main")
    for name in EXECUTION:  # the full model, executed differently
        v = matrix[name]
        assert (v.kind, v.retrain, v.overlay, v.label) == ("execution", None, None, "execution"), (
            name
        )
    assert (
        matrix["temporal_teacher"].deploy_stage == "stage1"
        and matrix["temporal_teacher"].group == "main"
    )
    assert (
        matrix["reference_only"].deploy_stage == "stage2"
        and matrix["no_force_correction"].deploy_stage == "stage3"
    )


def test_runs_are_shared_exactly_where_a_variant_reuses_the_full_model(tmp_path):
    from fdl.ablation_matrix import expand, plan_cells

    cfg = _cfg(tmp_path)
    cells = {c.variant.name: c for c in plan_cells(cfg, expand(cfg), [TASK], 2)}
    full = {stage: path for stage, path, _ in cells["full"].runs}
    assert list(full) == ["stage1", "stage2", "stage3"]
    dirs = lambda name: {stage: path for stage, path, _ in cells[name].runs}  # noqa: E731
    assert dirs("no_delay_correction") == full and dirs("reference_only") == {
        s: full[s] for s in ("stage1", "stage2")
    }
    assert dirs("temporal_teacher") == {"stage1": full["stage1"]}
    single = dirs("single_head")
    assert single["stage1"] == full["stage1"] and single["stage2"] == full["stage2"]
    assert single["stage3"] != full["stage3"] and single["stage3"].name.endswith("-single_head")
    zero = dirs("zero_wrench_query")  # no stage 2: stage 3 builds on the teacher directly
    assert (
        list(zero) == ["stage1", "stage3"]
        and zero["stage1"] == full["stage1"]
        and zero["stage3"] != full["stage3"]
    )
    assert dirs("forcevla")["stage1"] != full["stage1"] and list(dirs("forcevla")) == ["stage1"]
    assert all(c.status == "untrained" and not c.done for c in cells.values())
    assert len({c.dir for c in cells.values()}) == len(cells)


def test_variants_are_discovered_from_the_overlay_folders(tmp_path, monkeypatch):
    from fdl.ablation_matrix import expand

    configs = tmp_path / "configs"
    shutil.copytree(config_dir(), configs)
    monkeypatch.setenv("FDL_CONFIG_DIR", str(configs))
    (configs / "ablations" / "bogus_target.yaml").write_text("run: {variant: bogus_target}\n")
    with pytest.raises(
        ConfigError, match="bogus_target"
    ):  # an overlay without a deployment variant
        expand(_cfg(tmp_path))
    (configs / "ablations" / "bogus_target.yaml").unlink()
    (configs / "baselines" / "forcevla.yaml").unlink()
    with pytest.raises(ConfigError, match="forcevla"):  # a retrained variant whose overlay is gone
        expand(_cfg(tmp_path))


def test_the_matrix_refuses_an_ablation_overlay_as_base(tmp_path):
    from fdl.ablation_matrix import expand

    with pytest.raises(ConfigError, match="base config"):
        expand(compose(["smoke", "ablations/single_head"], _overrides(tmp_path)))


def test_dry_run_prints_the_matrix_and_ends_with_the_variant_names(tmp_path, capsys):
    from fdl.ablation_matrix import expand
    from fdl.cli import main

    assert (
        main(
            ["ablations", "--profile", "smoke", *_overrides(tmp_path), "--trials", "2", "--dry-run"]
        )
        == 0
    )
    lines = capsys.readouterr().out.strip().splitlines()
    summary = json.loads(lines[-1])
    names = [v.name for v in expand(_cfg(tmp_path))]
    assert summary["variants"] == names and summary["finished"] == []
    assert summary["tasks"] == [
        "usb_insertion",
        "whiteboard_wiping",
        "plug_insertion",
        "drawer_opening",
    ]  # the paper's
    assert (
        main(
            [
                "ablations",
                "--profile",
                "smoke",
                "tasks/usb_insertion",
                *_overrides(tmp_path),
                "--dry-run",
            ]
        )
        == 0
    )
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["tasks"] == [
        TASK
    ]  # the task the config names
    assert (
        summary["kinds"]["single_head"] == "retrain stage3"
        and summary["kinds"]["forcevla"] == "retrain stage1"
    )
    assert summary["kinds"]["ta_vla"] == "retrain stage1"
    assert summary["kinds"]["reference_only"] == "execution"
    heads = {line.split()[0]: line for line in lines[:-1] if line and not line.startswith(" ")}
    for name in names:
        assert name in heads, name
        assert summary["kinds"][name] in heads[name]
    assert any("stage3" in line and "single_head" in line and "train" in line for line in lines)
    # trains and writes nothing
    assert not (tmp_path / "runs").exists() and not (tmp_path / "data").exists()


@pytest.fixture
def fake_pipeline(tmp_path, monkeypatch):
    """Finished (fake) runs for every variant, no training, and an evaluate() that
    counts its calls."""
    import fdl.ablation_matrix as ab
    from fdl.evaluate import eval_seeds
    from fdl.evaluate.metrics import TrialResult

    cfg = _cfg(tmp_path)
    for cell in ab.plan_cells(cfg, ab.expand(cfg), [TASK], 2):
        for _, path, _ in cell.runs:
            path.mkdir(parents=True, exist_ok=True)
            (path / "metrics.json").write_text('{"steps": 1}')
    monkeypatch.setattr(ab, "ensure_methods", lambda cfg, methods, train=True: [])
    calls = []

    def evaluate(cfg, methods, *, tasks, trials, out, **kwargs):
        (method,), (task,) = methods, tasks
        calls.append(method)
        rows = [
            TrialResult(
                method,
                task,
                "default",
                1,
                seed,
                i,
                0.0,
                success=i % 2 == 0,
                failed=False,
                completion_s=3.0 if i % 2 == 0 else None,
                peak_force_n=5.0 + i,
                duration_s=4.0,
                reference_queries=10,
                student_queries=100,
                student_fraction=0.9,
                wall_s=0.1,
                peak_true_force_n=9.0 + i,
            ).row()
            for i, seed in enumerate(eval_seeds(cfg, task, trials))
        ]
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "trials.json").write_text(json.dumps({"trials": rows}))
        return {"plots": []}

    monkeypatch.setattr(ab, "evaluate", evaluate)
    return cfg, calls


def test_finished_cells_are_skipped_on_rerun_and_only_missing_or_stale_ones_evaluated(
    fake_pipeline, tmp_path, capsys
):
    import fdl.ablation_matrix as ab
    from fdl.cli import main

    cfg, calls = fake_pipeline
    names = [v.name for v in ab.expand(cfg)]
    first = ab.run_ablations(cfg, trials=2, progress=False)
    assert sorted(calls) == sorted(names) and first["evaluated"] == [f"{n}/{TASK}" for n in names]
    tables = Path(first["files"]["tables"]).read_text()
    assert (
        "**Table II.**" in tables and "**Table IV.**" in tables and "Paired differences" in tables
    )
    assert "Zero-wrench teacher query" in tables and "ForceVLA" in tables
    rows = json.loads(Path(first["files"]["trials_json"]).read_text())["trials"]
    assert len(rows) == 2 * len(names) and {r["seed"] for r in rows} == {
        103000,
        103001,
    }  # paired seeds
    assert Path(first["out"]).parent == tmp_path / "runs" / "ablations" / "smoke"

    calls.clear()
    second = ab.run_ablations(cfg, trials=2, progress=False)
    assert calls == [] and second["evaluated"] == [] and len(second["skipped"]) == len(names)
    assert Path(second["files"]["tables"]).read_text() == tables

    # a cell killed before its cell.json was written is evaluated again, alone
    cell = ab.cell_dir(cfg, TASK, "single_head", 2)
    (cell / ab.CELL_FILE).unlink()
    ab.run_ablations(cfg, trials=2, progress=False)
    assert calls == ["single_head"]

    # retraining the full student makes exactly the cells that execute it stale
    calls.clear()
    (runs.run_dir(cfg, "stage3") / "metrics.json").write_text('{"steps": 2}')
    ab.run_ablations(cfg, trials=2, progress=False)
    assert sorted(calls) == sorted(
        [
            "full",
            "no_force_correction",
            "no_delay_correction",
            "zeroed_correction_input",
            "shuffled_correction_input",
        ]
    )

    # so is a changed deployment setting for every cell; the dry run reports the finished cells
    calls.clear()
    assert (
        main(
            ["ablations", "--profile", "smoke", *_overrides(tmp_path), "--trials", "2", "--dry-run"]
        )
        == 0
    )
    assert len(json.loads(capsys.readouterr().out.strip().splitlines()[-1])["finished"]) == len(
        names
    )
    assert (
        main(
            [
                "ablations",
                "--profile",
                "smoke",
                *_overrides(tmp_path),
                "deploy.clip_total_translation_mm=2.0",
                "--trials",
                "2",
                "--dry-run",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert (
        json.loads(out.strip().splitlines()[-1])["finished"] == []
        and " stale " in out
        and calls == []
    )


@pytest.mark.slow
def test_fdl_ablations_end_to_end_on_the_smoke_profile_resumes(tmp_path, capsys):
    from fdl.cli import main

    args = [
        "ablations",
        "--profile",
        "smoke",
        f"tasks/{TASK}",
        *_overrides(tmp_path),
        "deploy.time_limit_s=2.0",
        "--trials",
        "1",
        "--variants",
        "single_head",
        "reference_only",
    ]
    assert main(args) == 0
    first = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (
        first["variants"] == ["full", "reference_only", "single_head"]
        and len(first["evaluated"]) == 3
    )
    tables = Path(first["tables"]).read_text()
    assert "Single combined-correction head" in tables and "Reference action only" in tables
    assert main(args) == 0
    second = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert second["evaluated"] == [] and sorted(second["skipped"]) == sorted(first["evaluated"])
    assert second["success_rate"] == first["success_rate"]


# --- the studies (fdl.studies), on top of the same evaluate() -------------------------------------


@pytest.fixture
def fake_evaluate(monkeypatch):
    import fdl.studies

    calls = []

    def evaluate(cfg, methods, **kwargs):
        calls.append({"cfg": cfg, "methods": methods, **kwargs})
        return {
            "out": str(kwargs["out"]),
            "methods": methods,
            "tasks": kwargs["tasks"],
            "env_variant": "x",
            "trials_per_task": kwargs["trials"],
            "statistics": {},
            "latency": {},
            "plots": [],
            "files": {"summary": "s"},
            "timing": {},
            "tables": {"latency": "L", "generalization": "G", "intervals": ""},
        }

    monkeypatch.setattr(fdl.studies, "evaluate", evaluate)
    return calls


def test_latency_study_runs_its_methods_over_the_latency_grid(tmp_path, fake_evaluate, capsys):
    from fdl.cli import main

    args = [
        "study",
        "latency",
        "smoke",
        *_overrides(tmp_path),
        "--trials",
        "2",
        "--latencies",
        "0.2",
        "0",
        "0.1",
    ]
    assert main(args) == 0
    (call,) = fake_evaluate
    assert (
        call["methods"] == ["full", "temporal_teacher", "rtc", "rtc_trained", "a2c2"]
        and call["latency_study"] is True
    )
    # By default the study runs the paper's insertion tasks, one per platform.
    assert call["latencies"] == [0.0, 0.1, 0.2] and call["tasks"] == [
        "usb_insertion",
        "plug_insertion",
    ]
    assert call["latency_trials"] == 2
    assert Path(call["out"]).parent == tmp_path / "runs" / "studies" / "latency"
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["study"] == "latency"
    # a clear error, nothing run
    assert main(["study", "latency", "smoke", "--latencies", "-0.1"]) == 2


def test_unseen_study_trains_on_the_default_objects_and_evaluates_on_the_unseen_ones(
    tmp_path, fake_evaluate
):
    from fdl.evaluate import task_config
    from fdl.studies import unseen_study

    cfg = _cfg(tmp_path)
    unseen_study(cfg, trials=2)
    (call,) = fake_evaluate
    assert call["methods"] == ["full", "temporal_teacher", "implicit_rdp"]
    assert call["tasks"] == ["usb_insertion", "object_flipping", "bimanual_whiteboard_wiping"]
    ucfg = call["cfg"]
    assert ucfg.deploy.env_variant == "unseen" and ucfg.task.variant == "default"
    for stage in ("stage1", "stage2", "stage3"):  # the very runs trained on the default objects
        assert runs.run_dir(task_config(ucfg, "object_flipping"), stage) == runs.run_dir(
            task_config(cfg, "object_flipping"), stage
        )
    with pytest.raises(ConfigError, match="task.variant"):
        unseen_study(compose(["smoke"], [*_overrides(tmp_path), "task.variant=unseen"]))
    with pytest.raises(ValueError, match="cabinet_opening"):
        unseen_study(cfg, tasks=["cabinet_opening"])
    assert len(fake_evaluate) == 1
