"""`--backend ray` (fdl.evaluate.ray_backend): the local backend's trials bit for bit, streamed back
as they finish; the ablation matrix's cells evaluated together and still resumable; a clear error
where Ray is missing.

The tests marked `ray` start a local Ray of 2 CPUs and need the ray extra (make test-ray); the
others run without it.
"""

import dataclasses
import json
import sys

import numpy as np
import pytest

from fdl.config import compose

METHODS = [
    "full",
    "temporal_teacher",
    "shuffled_correction_input",
]  # a student, a direct teacher, the wrench bank
INSTALL = "pip install -e '.[ray]'"


def _overrides(root) -> list[str]:
    return [f"run.root={root / 'runs'}", f"data.root={root / 'data'}", "deploy.time_limit_s=2.0"]


# --- without Ray (the default suite) --------------------------------------------------------------


@pytest.mark.parametrize(
    "head, flags",
    [
        (["eval", "smoke"], ["--methods", "full"]),
        (["ablations", "--profile", "smoke"], []),
        (["study", "latency", "smoke"], []),
        (["study", "unseen", "smoke"], []),
    ],
)
def test_backend_ray_without_ray_is_one_line_naming_the_install_before_anything_runs(
    tmp_path, monkeypatch, capsys, head, flags
):
    from fdl.cli import main

    # `import ray` raises ImportError, as where it is not installed
    monkeypatch.setitem(sys.modules, "ray", None)
    assert main([*head, *_overrides(tmp_path), *flags, "--trials", "1", "--backend", "ray"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and INSTALL in err[0] and "--backend ray" in err[0], err
    # nothing collected or trained
    assert not (tmp_path / "runs").exists() and not (tmp_path / "data").exists()


def test_an_address_without_the_ray_backend_is_refused(tmp_path, capsys):
    from fdl.cli import main

    assert (
        main(["eval", "smoke", *_overrides(tmp_path), "--methods", "full", "--address", "auto"])
        == 2
    )
    assert "add --backend ray" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


# --- with a local Ray -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A smoke dataset and the smoke runs of every method evaluated here (stages
    1-3), in a tmp root."""
    from fdl.evaluate import ensure_methods

    root = tmp_path_factory.mktemp("ray")
    ensure_methods(
        compose(["smoke"], _overrides(root) + ["trainer.threads=1"]), METHODS + ["reference_only"]
    )
    return root


def _same_trials(local, remote) -> None:
    """Equal rows (but wall time and output paths) and per-tick traces, trial by trial."""

    def strip(row):
        return {k: v for k, v in row.items() if k not in ("wall_s", "trace_path", "video_path")}

    assert [strip(r.row()) for r in remote] == [strip(r.row()) for r in local]
    for a, b in zip(local, remote, strict=True):
        assert a.trace is not None and b.trace.keys() == a.trace.keys()
        for key, value in a.trace.items():
            np.testing.assert_array_equal(b.trace[key], value, err_msg=f"{a.method} {a.seed} {key}")


@pytest.mark.ray
def test_ray_trials_are_the_local_backends_for_the_same_batches_and_arrive_one_by_one(
    trained, one_torch_thread
):
    from fdl.evaluate.ray_backend import RayBackend
    from fdl.evaluate.rollouts import eval_seeds, run_jobs, trial_jobs

    cfg = compose(["smoke"], _overrides(trained))
    jobs = trial_jobs(cfg, METHODS, eval_seeds(cfg, trials=3), traces=3)
    with RayBackend(num_cpus=2) as backend:
        assert backend.slots == 2
        for batch in (
            2,
            1,
        ):  # lockstep groups of 2 and 1 trial (two tasks per method), and one trial per task
            local = run_jobs(jobs, progress=False, batch=batch)  # the same groups in this process
            # the trials differ: equality below is no coincidence
            assert len({r.peak_force_n for r in local}) > 1
            arrived: list[tuple[int, str, int]] = []
            remote = run_jobs(
                jobs,
                progress=False,
                batch=batch,
                backend=backend,
                on_result=lambda i, result, seen=arrived: seen.append(
                    (i, result.method, result.seed)
                ),
            )
            _same_trials(local, remote)
            assert sorted(arrived) == [(i, j.spec.method, j.seed) for i, j in enumerate(jobs)]
        # a node that does not see the runs (no shared filesystem): one line naming
        # the path and the node
        elsewhere = dataclasses.replace(
            jobs[0], spec=dataclasses.replace(jobs[0].spec, teacher_ckpt="/nowhere/x.ckpt")
        )
        with pytest.raises(
            FileNotFoundError, match=r"^/nowhere/x.ckpt is not on Ray node .*shared filesystem"
        ):
            run_jobs([elsewhere], progress=False, batch=1, backend=backend)


@pytest.mark.ray
def test_an_address_nothing_answers_is_one_line_not_an_endless_wait():
    from fdl.evaluate.ray_backend import RayBackend

    with pytest.raises(
        ValueError, match=r"^no Ray cluster at --address 127.0.0.1:1 .*ray start --head"
    ):
        with RayBackend("127.0.0.1:1"):
            pass


@pytest.mark.ray
def test_fdl_eval_with_the_ray_backend_writes_the_local_backends_trials_traces_and_tables(
    trained, tmp_path, capsys
):
    from fdl.cli import main
    from fdl.evaluate.metrics import TrialResult

    outputs = {}
    for backend in ("local", "ray"):
        out = tmp_path / backend
        assert (
            main(
                [
                    "eval",
                    "smoke",
                    *_overrides(trained),
                    "--methods",
                    *METHODS,
                    "--trials",
                    "2",
                    "--traces",
                    "2",
                    "--out",
                    str(out),
                    "--backend",
                    backend,
                    "--workers",
                    "1" if backend == "local" else "2",
                ]
            )
            == 0
        )
        summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        rows = json.loads((out / "trials.json").read_text())["trials"]
        results = [TrialResult.from_row(r) for r in rows]
        for r in results:
            r.trace = dict(np.load(out / r.trace_path))
        outputs[backend] = summary, results, (out / "tables.md").read_text()
    (local, local_trials, local_tables), (ray, ray_trials, ray_tables) = (
        outputs["local"],
        outputs["ray"],
    )
    _same_trials(local_trials, ray_trials)
    assert len(ray_trials) == 2 * len(METHODS) and ray_tables == local_tables
    for key in ("success_rate", "peak_force_n", "completion_s", "peak_true_force_n"):
        assert ray[key] == local[key], key


@pytest.mark.ray
def test_the_matrix_on_ray_evaluates_its_cells_together_and_stays_resumable(trained, capsys):
    from fdl import ablation_matrix
    from fdl.cli import main

    args = [
        "ablations",
        "--profile",
        "smoke",
        "tasks/usb_insertion",
        *_overrides(trained),
        "--trials",
        "2",
        "--variants",
        "reference_only",
    ]
    assert main(args) == 0
    local = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    cfg = compose(["smoke"], _overrides(trained))
    cells = [
        ablation_matrix.cell_dir(cfg, "usb_insertion", name, 2)
        for name in ("full", "reference_only")
    ]
    local_rows = [ablation_matrix.read_cell(c)["trials"] for c in cells]
    local_tables = open(local["tables"]).read()
    for cell in cells:  # as if the local run had been killed before either cell was written
        (cell / ablation_matrix.CELL_FILE).unlink()

    assert main([*args, "--backend", "ray", "--workers", "2"]) == 0
    out, err = capsys.readouterr()
    remote = json.loads(out.strip().splitlines()[-1])
    assert sorted(remote["evaluated"]) == sorted(local["evaluated"]) and remote["skipped"] == []
    # both queued before either was written
    assert "cell 1/2 queued" in err and "cell 2/2 finished" in err

    def strip(rows):
        return [{k: v for k, v in r.items() if k not in ("wall_s", "trace_path")} for r in rows]

    for cell, rows in zip(cells, local_rows, strict=True):
        assert strip(ablation_matrix.read_cell(cell)["trials"]) == strip(rows), cell
    assert open(remote["tables"]).read() == local_tables
    assert remote["success_rate"] == local["success_rate"]

    # finished cells are skipped: nothing for Ray to do
    assert main([*args, "--backend", "ray"]) == 0
    again = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert again["evaluated"] == [] and sorted(again["skipped"]) == sorted(local["evaluated"])
