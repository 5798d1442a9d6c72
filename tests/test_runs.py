"""Training runs: config checked before writing, the same-config rule, finiteness, exact resume,
safe checkpoints."""

import json
import os
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from lightning.pytorch.callbacks import Callback
from omegaconf import OmegaConf

from fdl import runs
from fdl.analysis import rollout_curve
from fdl.analysis.rollout_curve import snapshots
from fdl.checkpoints import CheckpointError
from fdl.config import ConfigError, compose, to_yaml
from fdl.digests import digest_path, verify, write_digest
from fdl.evaluate.rollouts import eval_seeds
from fdl.stages.agnostic import load_teacher
from fdl.training import train
from sim.dataset import write_episode, write_info
from sim.recorder import RecorderConfig, collect, dataset_info, record_episode

IMAGE = 16
TINY = [
    "model.d_model=16",
    "model.n_heads=2",
    "model.horizon=6",
    "model.vision_channels=[4,8]",
    "model.tcn.channels=8",
    "model.max_instruction_tokens=8",
    f"data.image_size={IMAGE}",
    "flow.sample_steps=2",
    "data.episodes=3",
    "data.batch_size=8",
    "trainer.progress_bar=false",
    "stage1.max_steps=12",
    "stage1.val_every_steps=6",
    "stage1.warmup_steps=2",
    "trainer.checkpoint_every_steps=5",
]

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    """Three short recorded episodes (2 train, 1 val): 5 training batches per epoch, the
    last one partial."""
    root = tmp_path_factory.mktemp("data")
    config = RecorderConfig.with_image_size(IMAGE, time_limit_s=0.6)
    path = root / f"usb_insertion-default-{IMAGE}px"
    path.mkdir()
    write_info(path, dataset_info("usb_insertion", "default", 0, True, False, config))
    for seed in range(3):
        write_episode(path, record_episode("usb_insertion", seed=seed, config=config).episode)
    return root


def cfg_of(tmp_path, data_root, *overrides):
    return compose(
        ["smoke"], [*TINY, f"run.root={tmp_path}/runs", f"data.root={data_root}", *overrides]
    )


class Killed(Exception):
    pass


class KillAt(Callback):
    """Dies at the end of training step `step`, before any checkpoint of that step is
    written (like a kill)."""

    def __init__(self, step):
        self.step = step

    def on_train_batch_end(self, trainer, *args):
        if trainer.global_step == self.step:
            raise Killed(self.step)


def final_state(cfg, stage="stage1"):
    return torch.load(runs.checkpoint(cfg, stage), weights_only=True)["state_dict"]


# the recipe's weight average and image shift resume too: the average and its count from the
# checkpoint, the shifts from the run seed and the global step
@pytest.mark.parametrize(
    "recipe", [(), ("stage1.ema_decay=0.9", "data.augment_shift_px=2")], ids=["plain", "recipe"]
)
def test_kill_and_resume_ends_exactly_like_an_uninterrupted_run(tmp_path, data_root, recipe):
    whole = cfg_of(tmp_path / "whole", data_root, *recipe)
    expected = train("stage1", whole)
    # epochs end in a partial batch
    assert expected["steps"] == 12 and expected["train_samples"] % 8 != 0

    cut = cfg_of(tmp_path / "cut", data_root, *recipe)
    # killed at 7: resumes after the validation at step 6 (mid-epoch); killed at 11: resumes from
    # the step checkpoint at 10 (an epoch boundary), so both kinds of resume point are crossed
    for step in (7, 11):
        with pytest.raises(Killed):
            train("stage1", cut, callbacks=[KillAt(step)])
        assert not runs.finished(cut, "stage1")
    with pytest.warns() as caught:
        assert train("stage1", cut) == expected
    assert not [w for w in caught if "not resumable" in str(w.message)]
    a, b = final_state(whole), final_state(cut)  # last.ckpt: the final step of both
    assert [k for k in a if not torch.equal(a[k], b[k])] == []


def test_the_weight_average_is_what_a_checkpoint_deploys_and_the_raw_weights_ride_beside_it(
    tmp_path, data_root
):
    cfg = cfg_of(tmp_path, data_root, "stage1.ema_decay=0.9")
    train("stage1", cfg)
    ckpt = torch.load(runs.checkpoint(cfg, "stage1"), weights_only=True)
    average, raw = ckpt["state_dict"], ckpt["current_model_state"]
    weights = [k for k in average if k.endswith(".weight")]
    assert weights and any(not torch.equal(average[k], raw[k]) for k in weights)
    assert int(ckpt["averaging_state"]["n_averaged"]) == 12  # one update per optimizer step
    teacher = load_teacher(runs.checkpoint(cfg, "stage1"))
    deployed = teacher.state_dict()
    assert all(
        torch.equal(deployed[k.removeprefix("teacher.")], v)
        for k, v in average.items()
        if k.startswith("teacher.") and k.removeprefix("teacher.") in deployed
    )


def test_snapshots_keep_the_weight_average_every_n_steps_and_never_change_the_run(
    tmp_path, data_root
):
    plain = cfg_of(tmp_path / "plain", data_root, "stage1.ema_decay=0.9")
    kept = cfg_of(
        tmp_path / "kept", data_root, "stage1.ema_decay=0.9", "trainer.snapshot_every_steps=4"
    )
    assert train("stage1", kept) == train("stage1", plain)
    found = snapshots(runs.run_dir(kept, "stage1"))
    assert list(found) == [4, 8, 12]
    final = torch.load(found[12], weights_only=True)
    last = torch.load(runs.checkpoint(kept, "stage1"), weights_only=True)
    assert int(final["averaging_state"]["n_averaged"]) == 12
    assert all(torch.equal(v, last["state_dict"][k]) for k, v in final["state_dict"].items())
    early = torch.load(found[4], weights_only=True)["state_dict"]
    assert any(not torch.equal(v, final["state_dict"][k]) for k, v in early.items())
    a, b = final_state(plain), final_state(kept)
    assert [k for k in a if not torch.equal(a[k], b[k])] == []


def test_the_rollout_curve_deploys_each_snapshot_on_the_validation_seeds(
    tmp_path, data_root, monkeypatch
):
    # the rollouts are faked (they are tested elsewhere): what is tested is which checkpoint and
    # seeds each trial gets, and how the outcomes come back per step
    cfg = cfg_of(tmp_path, data_root, "trainer.snapshot_every_steps=4")
    train("stage1", cfg)
    deployed = []

    def fake_rollouts(jobs, workers, progress, batch):
        deployed.extend((job.spec.teacher_ckpt, job.seed) for job in jobs)
        return [
            SimpleNamespace(success=job.spec.teacher_ckpt.endswith("step-8.ckpt")) for job in jobs
        ]

    monkeypatch.setattr(rollout_curve, "run_jobs", fake_rollouts)
    report = rollout_curve.run(cfg, "temporal_teacher", trials=4)
    validation = eval_seeds(
        OmegaConf.merge(cfg, {"deploy": {"seed_split": "validation"}}), trials=4
    )
    assert [seed for _, seed in deployed] == validation * 3
    assert [path.rsplit("/", 1)[1] for path, _ in deployed[::4]] == [
        "step-4.ckpt",
        "step-8.ckpt",
        "step-12.ckpt",
    ]
    assert report["successes"] == {"4": 0, "8": 4, "12": 0}
    assert [f["chosen_step"] for f in report["folds"]] == [8, 8]
    assert report["selection_gain"] == 1.0
    written = runs.run_dir(cfg, "stage1") / "rollout_curve-temporal_teacher.json"
    assert json.loads(written.read_text())["successes"] == report["successes"]


def test_a_config_error_writes_nothing_and_a_failed_setup_locks_nothing(tmp_path, data_root):
    with pytest.raises(ConfigError, match=r"stage1.max_steps=-5 is invalid"):
        cfg_of(tmp_path, data_root, "stage1.max_steps=-5")
    bad = cfg_of(tmp_path, data_root, "data.cameras=[external]")  # the dataset has two cameras
    with pytest.raises(ValueError, match="cameras"):
        train("stage1", bad, callbacks=[KillAt(1)])
    assert not (runs.run_dir(bad, "stage1") / "config.yaml").exists()
    # a directory without a checkpoint takes any config
    out = runs.run_dir(bad, "stage1")
    out.mkdir(parents=True)
    (out / "config.yaml").write_text(to_yaml(cfg_of(tmp_path, data_root, "stage1.lr=0.5")))
    with pytest.raises(Killed):
        train("stage1", cfg_of(tmp_path, data_root, "stage1.max_steps=6"), callbacks=[KillAt(1)])


def test_same_config_rule_compares_result_keys_and_names_each_difference(tmp_path, data_root):
    cfg = cfg_of(tmp_path, data_root, "stage1.max_steps=6")
    metrics = train("stage1", cfg)
    timing = json.loads((runs.run_dir(cfg, "stage1") / "timing.json").read_text())
    assert timing["train_s"] > 0 and timing["setup_s"] >= 0  # its wall time, for the estimates
    out = runs.run_dir(cfg, "stage1")
    # what earlier code wrote: the full resolved config, without keys added since and with keys
    # since removed from sections that never change a result (deploy)
    old = OmegaConf.to_container(cfg, resolve=True)
    del old["trainer"]["checkpoint_every_steps"]
    old["deploy"]["clip_force"] = 3.0
    (out / "config.yaml").write_text(OmegaConf.to_yaml(old))
    machine_local = [
        "data.collect_workers=1",
        "data.num_workers=1",
        "trainer.progress_bar=true",
        "trainer.log_every_n_steps=3",
        "trainer.threads=1",
        "trainer.checkpoint_every_steps=2",
    ]
    assert (
        train("stage1", cfg_of(tmp_path, data_root, "stage1.max_steps=6", *machine_local))
        == metrics
    )
    changed = cfg_of(
        tmp_path, data_root, "stage1.max_steps=6", "stage1.lr=0.001", "model.dropout=0.1"
    )
    with pytest.raises(
        ConfigError,
        match=r"different config: model.dropout: 0.0 \(run\) vs 0.1 \(now\); "
        r"stage1.lr: 0.0003 \(run\) vs 0.001 \(now\); remove",
    ):
        train("stage1", changed)


def test_non_finite_metrics_never_mark_a_run_finished(tmp_path, data_root):
    class Poison(Callback):
        def on_train_end(self, trainer, module):
            with torch.no_grad():
                for p in module.parameters():
                    p.fill_(float("nan"))

    cfg = cfg_of(tmp_path, data_root, "stage1.max_steps=6")
    with pytest.raises(
        runs.RunError, match=r"non-finite metrics \[.*'val/flow_loss'.*not marked finished"
    ):
        train("stage1", cfg, callbacks=[Poison()])
    assert not runs.finished(cfg, "stage1")


def test_corrupt_run_files_are_named_with_what_to_do(tmp_path, data_root):
    cfg = cfg_of(tmp_path, data_root, "stage1.max_steps=6")
    with pytest.raises(Killed):
        train("stage1", cfg, callbacks=[KillAt(6)])
    last = runs.checkpoint(cfg, "stage1")
    last.write_bytes(last.read_bytes()[:1000])  # truncated
    with pytest.raises(
        CheckpointError, match=rf"^{last} is not the file that was written .*remove it to retrain"
    ):
        train("stage1", cfg)
    digest_path(last).unlink()  # without its digest: the truncated file is still named
    with (
        pytest.warns(UserWarning, match="no digest"),
        pytest.raises(CheckpointError, match=rf"corrupt checkpoint: {last} .*remove it to retrain"),
    ):
        train("stage1", cfg)
    last.unlink()
    train("stage1", cfg)
    metrics = runs.run_dir(cfg, "stage1") / "metrics.json"
    metrics.write_text('{"val/flow_loss": 1.0')
    with pytest.raises(runs.RunError, match=rf"{metrics} is corrupt .*remove it"):
        train("stage1", cfg)
    # valid JSON to Python, never finished
    metrics.write_text('{"val/flow_loss": NaN, "train/flow_loss": 1.0}')
    with pytest.raises(
        runs.RunError, match=r"non-finite metrics \(val/flow_loss\): the run did not finish"
    ):
        runs.finished(cfg, "stage1")
    metrics.write_text('{"val/flow_loss": 1.0}')
    config = runs.run_dir(cfg, "stage1") / "config.yaml"
    config.write_text("")
    with pytest.raises(
        ConfigError, match=r"config.yaml is empty or corrupt, not a different config: restore it"
    ):
        train("stage1", cfg)


def test_a_checkpoint_whose_bytes_changed_or_whose_weights_are_not_finite_is_refused(
    tmp_path, data_root
):
    cfg = cfg_of(tmp_path, data_root, "stage1.max_steps=6")
    train("stage1", cfg)
    best = runs.checkpoint(cfg, "stage1", "best")
    # both written with their digests
    assert verify(best, "") and verify(runs.checkpoint(cfg, "stage1"), "")
    ckpt = torch.load(best, weights_only=True)
    data = bytearray(best.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 16] = bytes(16)  # 16 bytes flipped inside the weights
    best.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=rf"^{best} is not the file that was written"):
        load_teacher(best)
    name = next(k for k, v in ckpt["state_dict"].items() if v.is_floating_point())
    # what a diverged run would save, with a valid digest
    ckpt["state_dict"][name].view(-1)[0] = float("inf")
    torch.save(ckpt, best)
    write_digest(best)
    with pytest.raises(
        CheckpointError, match=rf"checkpoint {best} holds non-finite weights \({name}\)"
    ):
        load_teacher(best)


class Payload:
    """Unpickling this runs code: writes the marker file."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_crafted_checkpoint_never_runs_even_when_the_environment_allows_pickles(
    tmp_path, data_root, monkeypatch
):
    cfg = cfg_of(tmp_path, data_root, "stage1.max_steps=6")
    with pytest.raises(Killed):
        train("stage1", cfg, callbacks=[KillAt(6)])
    last, marker = runs.checkpoint(cfg, "stage1"), tmp_path / "payload-ran"
    ckpt = torch.load(last, weights_only=True)
    ckpt["payload"] = Payload(str(marker))
    torch.save(ckpt, last)
    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    with pytest.raises(CheckpointError, match=rf"^{last} is not the file that was written"):
        train("stage1", cfg)  # its digest tells first
    # a crafted file with a digest to match: the weights-only load still refuses it
    write_digest(last)
    with pytest.raises(CheckpointError, match=rf"untrusted or corrupt checkpoint: {last}"):
        train("stage1", cfg)
    assert not marker.exists()
    assert os.environ["TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD"] == "1"


def test_non_finite_data_fails_validation_naming_the_episode_and_stream(tmp_path, data_root):
    import shutil

    import h5py

    from sim.dataset import Dataset

    root = tmp_path / "data"
    shutil.copytree(data_root, root)
    path = sorted((root / f"usb_insertion-default-{IMAGE}px").glob("episode_*.h5"))[1]
    with h5py.File(path, "r+") as f:
        f["action/pos"][3, 0, 1] = np.nan
    with pytest.raises(ValueError, match=rf"{path.name}: action/pos has 1 non-finite value"):
        Dataset(path.parent).validate()
    with pytest.raises(ValueError, match=rf"{path.name}: action/pos has 1 non-finite value"):
        train("stage1", cfg_of(tmp_path, root, "stage1.max_steps=6"))
    assert not runs.run_dir(cfg_of(tmp_path, root), "stage1").exists()
    with pytest.raises(
        ValueError,
        match=rf"delete {path.name} and rerun the same `fdl collect` command to record it",
    ):
        Dataset(path.parent).validate()
    path.unlink()  # the advice, followed: the collection resumes and records that seed again
    collect(
        "usb_insertion",
        3,
        path.parent,
        keep_failed=True,
        progress=False,
        config=RecorderConfig.with_image_size(IMAGE, time_limit_s=0.6),
    )
    Dataset(path.parent).validate()
    assert path.is_file()


def test_one_process_trains_a_run_directory_at_a_time(tmp_path, data_root):
    cfg = cfg_of(tmp_path, data_root, "stage1.max_steps=6")
    out = runs.run_dir(cfg, "stage1")
    with runs.exclusive(
        out.parent / f".{out.name}.lock", "training"
    ):  # as another `fdl train` would hold it
        with pytest.raises(
            runs.RunError, match=rf"another training of {out} is running \(pid {os.getpid()} on "
        ):
            train("stage1", cfg)
    assert not (out / "config.yaml").exists()  # the refused process wrote nothing
    train("stage1", cfg)
    assert runs.finished(cfg, "stage1")
