"""Task names on the command line and in the entry points: one clear error before anything
trains or is written."""

import pytest

from fdl.cli import main
from fdl.config import compose
from sim import TASKS


def _roots(tmp_path) -> list[str]:
    return [f"run.root={tmp_path / 'runs'}", f"data.root={tmp_path / 'data'}"]


def _created(tmp_path) -> list[str]:
    return sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*"))


def _assert_names_the_bad_task_and_the_valid_ones(err: str, bad: str = "no_such_task") -> None:
    assert f"unknown task {bad!r}" in err and "valid tasks: " + ", ".join(TASKS) in err, err
    assert "finished run" not in err  # not blamed on a missing run


@pytest.mark.parametrize("no_train", [[], ["--no-train"]])
def test_eval_with_an_unknown_task_fails_clearly_and_creates_nothing(tmp_path, capsys, no_train):
    args = [
        "eval",
        "smoke",
        *_roots(tmp_path),
        "--methods",
        "reference_only",
        "--tasks",
        "no_such_task",
        *no_train,
    ]
    assert main(args) == 2
    _assert_names_the_bad_task_and_the_valid_ones(capsys.readouterr().err)
    assert _created(tmp_path) == []


def test_eval_lists_every_unknown_task_and_accepts_none_of_them(tmp_path, capsys):
    args = [
        "eval",
        "smoke",
        *_roots(tmp_path),
        "--methods",
        "full",
        "--tasks",
        "usb_insertion",
        "nope",
        "no_such_task",
    ]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert (
        "unknown tasks 'nope', 'no_such_task'" in err
        and "usb_insertion" in err.split("valid tasks: ")[1]
    )
    assert _created(tmp_path) == []


def test_eval_needs_the_env_variant_of_every_task(tmp_path, capsys):
    args = [
        "eval",
        "smoke",
        *_roots(tmp_path),
        "deploy.env_variant=unseen",
        "--methods",
        "full",
        "--tasks",
        "usb_insertion",
        "cabinet_opening",
        "--no-train",
    ]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "'cabinet_opening' has no 'unseen' env variant" in err, err
    valid = [t for t in TASKS if t in ("usb_insertion", "object_flipping")]
    assert f"valid tasks for it: {', '.join(valid)}" in err, err
    assert _created(tmp_path) == []


@pytest.mark.parametrize("study", ["latency", "unseen"])
def test_studies_with_an_unknown_task_fail_clearly_and_create_nothing(tmp_path, capsys, study):
    assert (
        main(["study", study, "smoke", *_roots(tmp_path), "--tasks", "no_such_task", "--no-train"])
        == 2
    )
    _assert_names_the_bad_task_and_the_valid_ones(capsys.readouterr().err)
    assert _created(tmp_path) == []


@pytest.mark.parametrize("dry_run", [[], ["--dry-run"]])
def test_ablations_with_an_unknown_task_fail_clearly_and_create_nothing(tmp_path, capsys, dry_run):
    args = [
        "ablations",
        "--profile",
        "smoke",
        *_roots(tmp_path),
        "--tasks",
        "no_such_task",
        "--trials",
        "1",
        *dry_run,
    ]
    assert main(args) == 2
    _assert_names_the_bad_task_and_the_valid_ones(capsys.readouterr().err)
    assert _created(tmp_path) == []


def test_the_python_entry_points_check_their_tasks_too(tmp_path):
    from fdl import ablation_matrix
    from fdl.evaluate import check_tasks, evaluate, task_config
    from fdl.studies import latency_study, unseen_study

    cfg = compose(["smoke"], _roots(tmp_path))
    assert check_tasks(cfg, ["usb_insertion", "button_pressing", "usb_insertion"]) == [
        "usb_insertion",
        "button_pressing",
    ]
    calls = [
        lambda: task_config(cfg, "no_such_task"),
        lambda: evaluate(cfg, ["full"], tasks=["no_such_task"]),
        lambda: latency_study(cfg, tasks=["no_such_task"]),
        lambda: unseen_study(cfg, tasks=["no_such_task"]),
        lambda: ablation_matrix.plan_cells(cfg, ablation_matrix.expand(cfg), ["no_such_task"], 1),
        lambda: ablation_matrix.run_ablations(cfg, tasks=["no_such_task"], trials=1),
    ]
    for call in calls:
        with pytest.raises(ValueError, match="unknown task 'no_such_task'; valid tasks: "):
            call()
    with pytest.raises(ValueError, match="'button_pressing' has no 'unseen' env variant"):
        unseen_study(cfg, tasks=["button_pressing"])
    with pytest.raises(ValueError, match=r"has no 'unseen' env variant \(task.variant\)"):
        check_tasks(
            compose(["smoke"], [*_roots(tmp_path), "task.variant=unseen"]), ["cabinet_opening"]
        )
    assert _created(tmp_path) == []
