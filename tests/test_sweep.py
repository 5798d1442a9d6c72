"""Optuna sweeps (fdl.sweeps): study-file validation, sampling bounds, resumption, the best
overlay, pruning."""

import copy
import json
import math
import os
from pathlib import Path

import lightning as L
import optuna
import pytest
import torch
import yaml
from torch.utils.data import DataLoader, TensorDataset

from fdl import runs
from fdl.config import compose
from fdl.sweeps import (
    Objective,
    StepPruningCallback,
    SweepError,
    identity,
    load_spec,
    make_storage,
    metric,
    open_study,
    parse_spec,
    study_name,
    suggest,
    trial_config,
    trial_variant,
    unexplained,
    write_best_overlay,
)

STUDY_FILE = Path(__file__).resolve().parents[1] / "sweeps" / "beta_lambda.yaml"
RAW = yaml.safe_load(STUDY_FILE.read_text())

optuna.logging.set_verbosity(optuna.logging.WARNING)


def spec_with(**changes):
    raw = copy.deepcopy(RAW)
    for dotted, value in changes.items():
        *parents, leaf = dotted.split("__")
        node = raw
        for p in parents:
            node = node[p]
        if value is KeyError:
            del node[leaf]
        else:
            node[leaf] = value
    return parse_spec(raw, "test.yaml")


def trivial(spec):
    """A cheap objective with an interior optimum, through the real search space."""

    def objective(trial):
        v = suggest(trial, spec.space)
        return (v["distill.beta"] - 0.5) ** 2 + math.log(v["distill.lambda_delay"]) ** 2

    return objective


def test_shipped_study_file():
    spec = load_spec(STUDY_FILE)
    assert (spec.name, spec.direction, spec.objective) == ("beta_lambda", "minimize", "val_loss")
    space = {p.key: p for p in spec.space}
    assert (
        space["distill.beta"].distribution,
        space["distill.beta"].low,
        space["distill.beta"].high,
    ) == ("uniform", 0.05, 1.0)
    assert (
        space["distill.lambda_delay"].distribution,
        space["distill.lambda_delay"].low,
        space["distill.lambda_delay"].high,
    ) == ("log_uniform", 0.1, 10.0)
    assert spec.sampler["type"] == "tpe" and spec.sampler["seed"] == 0
    assert (
        spec.pruner["type"] == "median"
        and "n_warmup_steps" in spec.pruner
        and "n_startup_trials" in spec.pruner
    )
    assert spec.storage is None and spec.best_overlay is None and spec.n_trials >= 1


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"n_trial": 3}, "unknown key 'n_trial' in test.yaml; did you mean 'n_trials'"),
        ({"sampler__sed": 1}, "unknown key 'sampler.sed'"),
        ({"pruner__n_warmup_step": 1}, "did you mean 'pruner.n_warmup_steps'"),
        (
            {"space__distill.lambda_delay__hihg": 3.0},
            "unknown key 'space.distill.lambda_delay.hihg'",
        ),
        ({"base__overlay": []}, "unknown key 'base.overlay'"),
        (
            {"space__distill.betta": {"distribution": "uniform", "low": 0.1, "high": 0.9}},
            "unknown config key 'distill.betta' in space.distill.betta of test.yaml; did you mean "
            "'distill.beta'",
        ),
        (
            {"space__distill.beta__high": 1.5},
            "leaves the valid values of distill.beta (distill.beta must be in (0, 1])",
        ),
        ({"space__distill.beta__low": 0.0}, "leaves the valid values of distill.beta"),
        (
            {"space__stage3.lr": {"distribution": "uniform", "low": 0.0, "high": 0.1}},
            "stage3.lr must be > 0",
        ),
        ({"space__distill.lambda_delay__low": 0.0}, "log_uniform range needs low > 0"),
        ({"space__distill.beta__low": 0.9, "space__distill.beta__high": 0.2}, "must be below high"),
        ({"space__distill.beta__distribution": "normal"}, "space.distill.beta.distribution"),
        ({"space__distill.beta__low": KeyError}, "space.distill.beta.low is missing"),
        ({"space__student.K": {"distribution": "uniform", "low": 1.0, "high": 4.0}}, "holds int"),
        (
            {"space__run.variant": {"distribution": "categorical", "choices": ["a"]}},
            "cannot be searched",
        ),
        ({"space": {}}, "space in test.yaml is empty"),
        ({"name": KeyError}, "key 'name' is missing"),
        ({"name": "a-b"}, "name in test.yaml must be"),
        ({"n_trials": "ten"}, "wrong type for key 'n_trials'"),
        ({"n_trials": True}, "wrong type for key 'n_trials'"),
        ({"n_trials": 0}, "at least 1"),
        ({"direction": "maximize"}, "must be 'minimize' for objective 'val_loss'"),
        ({"objective": "success"}, "objective in test.yaml must be one of"),
        ({"sampler__type": "cmaes"}, "sampler.type"),
        ({"pruner__type": "hyperband"}, "pruner.type"),
        ({"pruner__n_warmup_steps": -1}, "must be >= 0"),
        ({"sim_seeds": []}, "sim_seeds"),
        ({"base": {"overrides": ["distill.beta=0.5"]}}, "sets a key the study searches"),
        ({"base": {"overrides": ["distill.beta"]}}, "not of the form key=value"),
    ],
)
def test_study_file_errors_name_the_key(changes, message):
    with pytest.raises(SweepError) as err:
        spec_with(**changes)
    assert message in str(err.value)


def test_the_sim_objective_maximizes_a_success_rate():
    from fdl.sweeps import success_rate

    spec = spec_with(objective="sim_success", direction="maximize")
    assert spec.direction == "maximize" and spec.sim_seeds == (0, 1, 2, 3, 4)
    assert success_rate(0.4) == 0.4 and success_rate({"success_rate": 0.6, "n": 5}) == 0.6
    with pytest.raises(SweepError, match="success_rate"):
        success_rate({"success": 1})


def test_missing_study_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_spec(tmp_path / "nope.yaml")


def test_sampling_respects_the_bounds():
    spec = load_spec(STUDY_FILE)
    study = optuna.create_study(sampler=optuna.samplers.TPESampler(seed=0, n_startup_trials=8))
    study.optimize(trivial(spec), n_trials=30)  # random start-up trials, then TPE
    betas = [t.params["distill.beta"] for t in study.trials]
    lambdas = [t.params["distill.lambda_delay"] for t in study.trials]
    assert all(0.05 <= b <= 1.0 for b in betas) and all(0.1 <= x <= 10.0 for x in lambdas)
    dists = study.trials[0].distributions
    assert not dists["distill.beta"].log and dists["distill.lambda_delay"].log
    assert min(lambdas) < 1.0 < max(lambdas)  # log-uniform: both decades get visited
    fixed = suggest(
        optuna.trial.FixedTrial({"distill.beta": 0.3, "distill.lambda_delay": 2.0}), spec.space
    )
    assert fixed == {"distill.beta": 0.3, "distill.lambda_delay": 2.0}


def test_trial_config_gets_its_values_and_its_own_run(tmp_path):
    spec = load_spec(STUDY_FILE)
    overrides = [f"run.root={tmp_path}"]
    cfg = trial_config(
        spec,
        ["smoke"],
        overrides,
        {"distill.beta": 0.25, "distill.lambda_delay": 3.5},
        trial_variant(spec, "full", 7),
    )
    assert (
        cfg.distill.beta == 0.25
        and cfg.distill.lambda_delay == 3.5
        and cfg.run.variant == "sweep-beta_lambda-t7"
    )
    other = trial_config(
        spec,
        ["smoke"],
        overrides,
        {"distill.beta": 0.5, "distill.lambda_delay": 1.0},
        trial_variant(spec, "full", 8),
    )
    assert runs.run_dir(cfg, "stage3") != runs.run_dir(other, "stage3")
    assert runs.run_dir(cfg, "stage2") == runs.run_dir(other, "stage2")  # upstream shared
    assert trial_variant(spec, "single_head", 3) == "single_head-sweep-beta_lambda-t3"
    base = compose(["smoke"], overrides)
    assert study_name(spec, base) == "beta_lambda-usb_insertion-smoke"
    assert (
        study_name(spec, compose(["smoke", "single_head"], overrides))
        == "beta_lambda-usb_insertion-smoke-single_head"
    )


def test_resumed_study_continues_its_trial_count(tmp_path):
    spec = load_spec(STUDY_FILE)
    base = compose(["smoke"], [f"run.root={tmp_path}"])
    url = f"sqlite:///{tmp_path / 'study.db'}"
    study = open_study(spec, "resume-test", make_storage(url), identity(spec, base))
    study.optimize(trivial(spec), n_trials=3)
    first = [t.params for t in study.trials]

    reopened = open_study(spec, "resume-test", make_storage(url), identity(spec, base))
    assert len(reopened.trials) == 3
    reopened.optimize(trivial(spec), n_trials=2)
    again = open_study(spec, "resume-test", make_storage(url), identity(spec, base))
    assert [t.number for t in again.trials] == [0, 1, 2, 3, 4]
    assert all(t.state == optuna.trial.TrialState.COMPLETE for t in again.trials)
    assert [t.params for t in again.trials[:3]] == first
    # the reseeded sampler draws new values
    assert all(t.params not in first for t in again.trials[3:])

    changed = compose(["smoke"], [f"run.root={tmp_path}", "student.d_model=16"])
    with pytest.raises(SweepError, match="student.d_model"):
        open_study(spec, "resume-test", make_storage(url), identity(spec, changed))
    # machine-local keys
    elsewhere = compose(["smoke"], [f"run.root={tmp_path}/other", "data.root=/elsewhere"])
    assert (
        len(open_study(spec, "resume-test", make_storage(url), identity(spec, elsewhere)).trials)
        == 5
    )


@pytest.mark.filterwarnings("ignore:Heartbeat of storage")
def test_a_killed_trial_is_retried_under_its_own_number(tmp_path, monkeypatch):
    import time

    import fdl.sweeps as sweep

    monkeypatch.setattr(sweep, "HEARTBEAT_S", 1)
    monkeypatch.setattr(sweep, "GRACE_S", 1)
    spec = load_spec(STUDY_FILE)
    storage = make_storage(f"sqlite:///{tmp_path / 'study.db'}")
    study = open_study(spec, "killed", storage)
    killed = study.ask({"distill.beta": optuna.distributions.FloatDistribution(0.05, 1.0)})
    storage.record_heartbeat(killed._trial_id)  # it was running ... and its process died
    time.sleep(2.5)
    numbers = []

    def objective(trial):
        numbers.append((trial.number, sweep.original_number(trial)))
        return trivial(spec)(trial)

    study = open_study(spec, "killed", storage)
    study.optimize(objective, n_trials=2)
    states = [t.state for t in study.trials]
    assert (
        states[0] == optuna.trial.TrialState.FAIL
        and states.count(optuna.trial.TrialState.COMPLETE) == 2
    )
    assert (
        1,
        0,
    ) in numbers  # the retry (trial 1) trains the run of trial 0, resuming its last.ckpt
    assert study.trials[1].params["distill.beta"] == killed.params["distill.beta"]


def test_best_overlay_is_a_valid_overlay(tmp_path):
    spec = load_spec(STUDY_FILE)
    study = optuna.create_study(
        study_name="best-test", sampler=optuna.samplers.RandomSampler(seed=1)
    )
    study.optimize(trivial(spec), n_trials=5)
    path = tmp_path / "sweep" / "best.yaml"
    best = write_best_overlay(study, path, "sqlite:///x.db")
    assert best.number == study.best_trial.number
    assert yaml.safe_load(path.read_text()) == {
        "distill": {
            "beta": best.params["distill.beta"],
            "lambda_delay": best.params["distill.lambda_delay"],
        }
    }
    cfg = compose(["smoke", str(path)], [f"run.root={tmp_path}"])
    assert cfg.distill.beta == best.params["distill.beta"]
    assert cfg.distill.lambda_delay == best.params["distill.lambda_delay"]
    with pytest.raises(SweepError, match="no complete trial"):
        write_best_overlay(optuna.create_study(), tmp_path / "none.yaml", "sqlite:///x.db")


def test_the_val_objective_does_not_depend_on_the_loss_weights():
    two_heads = {
        "val/loss": 7.0,
        "val/fve_force": 0.5,
        "val/fve_delay": 0.9,
        "val/fve_force_step1": 0.1,
    }
    assert unexplained(two_heads) == pytest.approx((0.5 + 0.1) / 2)
    assert unexplained({"val/fve_sum": torch.tensor(0.75)}) == pytest.approx(0.25)  # single_head
    assert metric({"val/loss": torch.tensor(2.0)}, "val/loss") == 2.0
    with pytest.raises(RuntimeError, match="val/fve_"):
        unexplained({"val/loss": 1.0})


class Tiny(L.LightningModule):
    def __init__(self):
        super().__init__()
        self.net = torch.nn.Linear(2, 1)

    def training_step(self, batch, batch_idx):
        x, y = batch
        return torch.nn.functional.mse_loss(self.net(x), y)

    def validation_step(self, batch, batch_idx):
        x, y = batch
        self.log("val/loss", torch.nn.functional.mse_loss(self.net(x), y))

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


def tiny_fit(tmp_path, trial, steps=6):
    torch.manual_seed(0)
    # 8 steps per epoch
    data = DataLoader(TensorDataset(torch.randn(64, 2), torch.randn(64, 1)), batch_size=8)
    trainer = L.Trainer(
        max_steps=steps,
        max_epochs=-1,
        val_check_interval=2,
        check_val_every_n_epoch=None,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        default_root_dir=tmp_path,
        callbacks=[StepPruningCallback(trial, "val/loss")],
    )
    module = Tiny()
    trainer.fit(module, data, data)
    # as fdl.training.train does after fit: must not report or prune
    trainer.validate(module, data, verbose=False)
    return trainer


def test_pruning_reports_at_training_steps_and_only_while_fitting(tmp_path):
    study = optuna.create_study(pruner=optuna.pruners.NopPruner())
    trial = study.ask()
    tiny_fit(tmp_path, trial)
    assert sorted(study.trials[0].intermediate_values) == [
        2,
        4,
        6,
    ]  # global steps, several per epoch

    # prunes at any report
    pruning = optuna.create_study(pruner=optuna.pruners.ThresholdPruner(upper=-1.0))
    trial = pruning.ask()
    with pytest.raises(optuna.TrialPruned, match="pruned at step 2"):
        tiny_fit(tmp_path, trial)


def slow_overrides(root: Path) -> list[str]:
    return [
        f"run.root={root}/runs",
        f"data.root={root}/data",
        "trainer.progress_bar=false",
        "data.episodes=4",
        "stage1.max_steps=4",
        "stage1.val_every_steps=2",
        "stage2.max_steps=2",
        "stage2.val_every_steps=2",
        "stage3.max_steps=4",
        "stage3.val_every_steps=2",
        "stage1.warmup_steps=1",
        "stage2.warmup_steps=1",
        "stage3.warmup_steps=1",
    ]


@pytest.mark.slow
def test_sweep_end_to_end_and_a_pruned_run_is_never_finished(tmp_path, capsys):
    from fdl.cli import main

    overrides = slow_overrides(tmp_path)
    assert (
        main(
            ["sweep", str(STUDY_FILE), "smoke", "tasks/usb_insertion", *overrides, "--trials", "2"]
        )
        == 0
    )
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["n_trials"] == 2 and summary["states"] == {"complete": 2}
    assert summary["storage"].endswith("runs/sweeps/beta_lambda-usb_insertion-smoke/study.db")
    assert set(summary["best_params"]) == {"distill.beta", "distill.lambda_delay"}
    assert (Path(summary["best_run"]) / "metrics.json").is_file()
    cfg = compose(["smoke", summary["best_overlay"]], overrides)
    assert cfg.distill.beta == summary["best_params"]["distill.beta"]

    # a rerun continues the same study: one more trial, numbered 2
    assert (
        main(
            ["sweep", str(STUDY_FILE), "smoke", "tasks/usb_insertion", *overrides, "--trials", "3"]
        )
        == 0
    )
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (
        summary["n_trials"] == 3
        and (tmp_path / "runs/stage3/usb_insertion-default-smoke-sweep-beta_lambda-t2").is_dir()
    )

    # a pruned trial keeps its run dir, gets pruned.json and no metrics.json
    spec = load_spec(STUDY_FILE)
    study = optuna.create_study(
        study_name="prune", pruner=optuna.pruners.ThresholdPruner(upper=0.0)
    )
    study.optimize(
        Objective(spec, ["smoke", "tasks/usb_insertion"], overrides, base_variant="prune"),
        n_trials=1,
    )
    trial = study.trials[0]
    assert trial.state == optuna.trial.TrialState.PRUNED
    out = Path(trial.user_attrs["run_dir"])
    assert (out / "config.yaml").is_file() and (out / "pruned.json").is_file()
    assert not (out / "metrics.json").exists()
    assert json.loads((out / "pruned.json").read_text())["step"] == 2


def test_a_trial_whose_process_is_gone_is_failed_and_retried_at_once(tmp_path):
    import socket
    import subprocess
    import sys

    from fdl.sweeps import fail_dead_trials, make_storage

    study = optuna.create_study(
        storage=make_storage(f"sqlite:///{tmp_path}/study.db"), study_name="s"
    )
    gone = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    dead_pid = int(gone.stdout)  # a process that has exited
    killed, running = (
        study.ask({"beta": optuna.distributions.FloatDistribution(0.0, 1.0)}),
        study.ask(),
    )
    killed.set_user_attr("holder", {"pid": dead_pid, "host": socket.gethostname()})
    # alive: left alone
    running.set_user_attr("holder", {"pid": os.getpid(), "host": socket.gethostname()})
    assert fail_dead_trials(study) == [killed.number]
    states = {t.number: t.state for t in study.trials}
    assert states[killed.number] == optuna.trial.TrialState.FAIL
    assert states[running.number] == optuna.trial.TrialState.RUNNING
    retry = [t for t in study.trials if t.number not in (killed.number, running.number)]
    assert len(retry) == 1 and retry[0].state == optuna.trial.TrialState.WAITING
    assert retry[0].params == killed.params  # the retry runs the killed trial's values
