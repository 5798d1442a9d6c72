"""TA-VLA: external joint torques J(q)^T w, the torque token in the action expert, and the
auxiliary torque head."""

import json

import mujoco
import numpy as np
import pytest
import torch
from lightning import Trainer
from torch.utils.data import DataLoader

import sim
from fdl.config import ConfigError, compose
from fdl.data.datamodule import DemoDataModule, batch_keys
from fdl.data.joint_torques import external_joint_torques, joint_torque_stream
from fdl.data.windows import episode_windows
from fdl.deploy.executor import ExecutorConfig
from fdl.deploy.inputs import JointTorqueHistory
from fdl.deploy.loop import AgentConfig, run_episode
from fdl.deploy.policy import Policy
from fdl.methods import METHODS
from fdl.models.flow import masked_mse
from fdl.models.temporal_teacher import random_batch
from fdl.stages.teacher import TeacherModule
from sim.dataset import write_episode, write_info
from sim.recorder import RecorderConfig, dataset_info, record_episode

IMAGE = 16
TINY = [
    "model.d_model=32",
    "model.n_heads=2",
    "model.horizon=12",
    "model.vision_channels=[4,8]",
    "model.tcn.channels=8",
    f"data.image_size={IMAGE}",
    "flow.sample_steps=4",
    "data.episodes=2",
    "data.batch_size=32",
]

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def episodes():
    """Recorded expert episodes: usb_insertion seeds 0 and 1 (16 px frames), plug_insertion
    seed 0 (two arms)."""
    config = RecorderConfig.with_image_size(IMAGE)
    usb = [record_episode("usb_insertion", seed=s, config=config).episode for s in (0, 1)]
    return {
        "usb_insertion": usb,
        "plug_insertion": [record_episode("plug_insertion", seed=0, cameras=False).episode],
    }


def mujoco_joint_torques(task: str, q: np.ndarray, wrench: np.ndarray) -> np.ndarray:
    """J^T w with MuJoCo's mj_jacSite at each arm's TCP site, in the world frame (the wrench rotated
    out of the arm's base frame): (N, A, 7) for q (N, A, 7) and wrench (N, A, 6)."""
    env = sim.make_env(task, cameras=False)
    model, data = env.model, env.data
    out = np.zeros(q.shape)
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    for i in range(len(q)):
        for a, arm in enumerate(env.arms):
            data.qpos[arm.qpos] = q[i, a]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        for a, arm in enumerate(env.arms):
            mujoco.mj_jacSite(model, data, jacp, jacr, arm.site)
            jac = np.concatenate([jacp, jacr])[:, arm.dof]
            world = np.concatenate(
                [arm.base_rot @ wrench[i, a, :3], arm.base_rot @ wrench[i, a, 3:]]
            )
            out[i, a] = jac.T @ world
    env.close()
    return out


@pytest.mark.parametrize("task", ["usb_insertion", "plug_insertion"])
def test_batched_joint_torques_equal_mujocos_jacobian_transpose_on_recorded_states(task, episodes):
    episode = episodes[task][0]
    q, wrench = episode["proprio/q"], episode["wrench/estimated"]
    contact = np.flatnonzero(np.linalg.norm(episode["wrench/true"][..., :3], axis=-1).max(-1) > 1.0)
    rows = np.unique(
        np.concatenate([contact[:: max(1, len(contact) // 40)], np.arange(0, len(q), 50)])
    )
    ours = external_joint_torques(q[rows], wrench[rows])  # one batched call over samples and arms
    reference = mujoco_joint_torques(task, q[rows], wrench[rows])
    assert ours.shape == (len(rows), episode.n_arms, 7)
    np.testing.assert_allclose(ours, reference, rtol=0, atol=1e-6)
    # contact torques of N*m, not zeros
    assert np.abs(reference[np.isin(rows, contact)]).max() > 0.5
    # the whole episode in one call: the same values per sample
    times, stream = joint_torque_stream(episode)
    np.testing.assert_array_equal(times, episode["wrench/time"])
    np.testing.assert_allclose(stream[rows], ours, rtol=0, atol=1e-12)


def test_training_windows_and_the_live_history_hold_the_same_torques(episodes):
    episode, horizon = episodes["usb_insertion"][0], 12
    w = episode_windows(
        episode, episode.cameras, horizon, 0.1, 100.0, 30.0, "joint_torque", future=True
    )
    assert w.force.shape == (len(w.time), 11, 7) and w.future_force.shape == (
        len(w.time),
        horizon,
        7,
    )
    times, stream = joint_torque_stream(episode)
    for i, t in enumerate(w.time):  # the future target: the torque sample in force at t + (j-1)/f_A
        step = np.searchsorted(times, t + np.arange(horizon) / 30.0 + 1e-6, side="right") - 1
        np.testing.assert_allclose(w.future_force[i], stream[step, 0], rtol=0, atol=1e-5)
    live = JointTorqueHistory(0.1, 100.0, n_arms=1)
    frames = iter(enumerate(w.time))
    i, frame_time = next(frames)
    for t, q, wrench in zip(times, episode["proprio/q"], episode["wrench/estimated"], strict=True):
        # as the loop feeds it, one observation per control tick
        live.observe(t, {"q": q, "wrench": wrench})
        if abs(t - frame_time) < 1e-6:
            values, mask = live.raw(t)
            np.testing.assert_array_equal(mask, w.force_mask[i])
            np.testing.assert_allclose(values, w.force[i], rtol=0, atol=1e-6)
            i, frame_time = next(frames, (None, np.inf))
    assert i is None  # every frame was compared
    with pytest.raises(ValueError, match="joint positions"):
        live.append(99.0, np.zeros((1, 6)), np.zeros(7))


def test_the_ta_vla_config_keys_are_validated():
    cfg = compose(["smoke", "baselines/ta_vla"])
    assert (
        cfg.model.force_signal == "joint_torque"
        and cfg.model.torque_head
        and cfg.model.torque_loss_weight == 1.0
    )
    assert cfg.run.teacher == cfg.run.variant == "ta_vla" and cfg.model.force_encoder == "tcn"
    base = compose(["smoke"])
    # every other teacher: unchanged
    assert base.model.force_signal == "wrench" and not base.model.torque_head
    with pytest.raises(ConfigError, match="model.torque_head=true predicts joint torques"):
        compose(["smoke"], ["model.torque_head=true"])
    with pytest.raises(ConfigError, match="needs a force encoder"):
        compose(["smoke", "baselines/ta_vla"], ["model.force_encoder=none"])
    with pytest.raises(ConfigError, match="model.torque_loss_weight"):
        compose(["smoke", "baselines/ta_vla"], ["model.torque_loss_weight=-1"])
    with pytest.raises(ConfigError, match="force_signal"):
        compose(["smoke"], ["model.force_signal=torque"])


# --- a tiny TA-VLA on recorded usb_insertion windows ----------------------------------------------


@pytest.fixture(scope="module")
def data(episodes, tmp_path_factory):
    """A two-episode dataset of the recorded usb_insertion episodes and its datamodule under
    the ta_vla overlay."""
    root = tmp_path_factory.mktemp("data")
    cfg = compose(
        ["smoke", "tasks/usb_insertion", "baselines/ta_vla"], TINY + [f"data.root={root}"]
    )
    directory = root / f"usb_insertion-default-{IMAGE}px"
    directory.mkdir()
    write_info(
        directory,
        dataset_info(
            "usb_insertion", "default", 0, False, False, RecorderConfig.with_image_size(IMAGE)
        ),
    )
    for episode in episodes["usb_insertion"]:
        write_episode(directory, episode)
    dm = DemoDataModule(cfg)
    dm.setup()
    return cfg, dm


def contact_batch(dm) -> dict[str, torch.Tensor]:
    """The 32 training windows up to the largest contact force and past it (the approach
    and the contact)."""
    rows = dict(zip(batch_keys(dm.cfg), dm.train_set.tensors, strict=True))
    start = max(0, int(rows["contact_force"].argmax()) - 24)
    return {k: v[start : start + 32] for k, v in rows.items()}


def test_the_datamodule_serves_normalized_torque_histories_and_future_torques(data):
    cfg, dm = data
    batch = contact_batch(dm)
    assert batch["force"].shape[-1] == 7 and batch["future_force"].shape == (32, 12, 7)
    assert dm.normalizer.wrench_mean.numel() == 7  # the force statistics are the torques'
    raw = dm.normalizer.unnormalize_wrenches(batch["force"][:, -1])
    # N*m in contact
    assert float(raw.abs().max()) > 0.5 and float(batch["contact_force"].max()) > 1.0


@pytest.fixture(scope="module")
def trained(data):
    """A tiny TA-VLA teacher overfitted on contact windows; (module, batch, torque losses
    before and after)."""
    cfg, dm = data
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # module fixtures come before the one_torch_thread fixture
    torch.manual_seed(0)
    module = TeacherModule(
        cfg,
        dm.tokenizer.vocab,
        dm.n_arms,
        len(cfg.data.cameras),
        normalizer_state=dm.normalizer.state_dict(),
    )
    batch = contact_batch(dm)
    optimizer = torch.optim.Adam(module.parameters(), lr=3e-3)

    def torque_loss():
        with torch.no_grad():
            return float(module.losses(batch, torch.Generator().manual_seed(1))["torque"])

    before = torque_loss()
    for step in range(40):
        losses = module.losses(batch, torch.Generator().manual_seed(step))
        optimizer.zero_grad()
        (losses["flow"] + cfg.model.torque_loss_weight * losses["torque"]).backward()
        optimizer.step()
    after = torque_loss()
    torch.set_num_threads(threads)
    return module.eval(), batch, before, after


def test_the_auxiliary_torque_head_is_trained_with_the_flow_loss(trained):
    module, batch, before, after = trained
    # the tiny overfit learns the future torques (a quarter off in 40 steps: 38 % on an AVX2 CPU,
    # over 50 % on AVX-512; the loss reads hidden states of noisy actions, so it has a floor)
    assert after < 0.75 * before, (before, after)
    teacher = module.teacher.train()
    teacher.zero_grad()
    module.losses(batch, torch.Generator().manual_seed(0))["torque"].backward()
    assert float(teacher.torque_head.weight.grad.abs().sum()) > 0
    # the torque objective shapes the shared action expert (the hidden states both outputs
    # read), not the head alone
    assert float(sum(p.grad.abs().sum() for p in teacher.expert.blocks.parameters())) > 0
    assert all(
        p.grad is None or not p.grad.any()
        for p in (teacher.null_force, *teacher.adapter.parameters())
    )
    teacher.eval()
    head = teacher.predict_torques(torch.zeros(2, 12, teacher.model_cfg.d_model))
    assert head.shape == (2, 12, 7)
    with torch.no_grad():
        terms = module.losses(batch, torch.Generator().manual_seed(2))
    assert set(terms) == {"flow", "torque"}
    mean_guess = masked_mse(
        torch.zeros_like(batch["future_force"]), batch["future_force"], batch["action_mask"]
    )
    # better than predicting the training mean torque
    assert float(terms["torque"]) < float(mean_guess)


def test_the_torque_history_changes_the_chunk_in_contact_and_enters_only_the_action_expert(trained):
    module, batch, _, _ = trained
    teacher = module.teacher
    touching = int(batch["contact_force"].argmax())
    # the last free window before it
    free = int(torch.nonzero(batch["contact_force"][:touching] == 0)[-1])
    assert float(batch["contact_force"][touching]) > 1.0 and batch["force_mask"][free].all()
    seen = {}
    hooks = [
        teacher.prefix_encoder.register_forward_hook(
            lambda m, i, o: seen.__setitem__("prefix", o.tokens)
        ),
        teacher.expert.register_forward_pre_hook(
            lambda m, args: seen.__setitem__("token", args[2])
        ),
    ]

    def chunk(history_row):  # everything from the contact window but the torque history
        take = lambda key, row: batch[key][row : row + 1]  # noqa: E731
        prefix = teacher.encode_prefix(
            take("images", touching), take("tokens", touching), take("token_mask", touching)
        )
        eps = torch.randn(1, 12, teacher.action_dim, generator=torch.Generator().manual_seed(0))
        out = teacher.sample(
            prefix,
            take("state", touching),
            (take("force", history_row), take("force_mask", history_row)),
            eps,
            "conditioned",
        )
        return out, seen["prefix"].clone(), seen["token"].clone()

    try:
        (own, prefix_own, token_own), (other, prefix_other, token_other) = (
            chunk(touching),
            chunk(free),
        )
    finally:
        for hook in hooks:
            hook.remove()
    assert torch.equal(prefix_own, prefix_other)  # the prefix never sees the torques
    # they reach the expert as its one force token
    assert not torch.allclose(token_own, token_other)
    torch.testing.assert_close(
        token_own,
        teacher.force_encoder(
            batch["force"][touching : touching + 1], batch["force_mask"][touching : touching + 1]
        ),
    )
    assert float((own - other).abs().max()) > 1e-2, float((own - other).abs().max())


def test_the_teacher_module_logs_the_torque_loss(tmp_path):
    cfg = compose(
        ["smoke", "baselines/ta_vla"], TINY + ["stage1.max_steps=2", "stage1.warmup_steps=1"]
    )
    module = TeacherModule(cfg, ["[PAD]", "[UNK]", "insert"], n_arms=1, n_cameras=2)
    norm = module.teacher.normalizer
    norm.fitted.fill_(True)
    batches = [
        random_batch(
            module.teacher, 4, image_size=IMAGE, generator=torch.Generator().manual_seed(s)
        )
        for s in range(2)
    ]
    trainer = Trainer(
        max_steps=2,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        limit_val_batches=1,
        default_root_dir=tmp_path,
    )
    trainer.fit(module, DataLoader(batches, batch_size=None), DataLoader(batches, batch_size=None))
    for key in (
        "train/flow_loss",
        "train/torque_loss",
        "train/loss",
        "val/flow_loss",
        "val/torque_loss",
    ):
        assert key in trainer.callback_metrics and torch.isfinite(trainer.callback_metrics[key]), (
            key
        )


def test_a_ta_vla_policy_feeds_the_live_torque_history_to_its_teacher(trained):
    module, _, _, _ = trained
    cfg, row = module.cfg, METHODS["ta_vla"]
    policy = Policy(
        row.name,
        module.teacher,
        ExecutorConfig.from_run_config(cfg, **row.executor),
        row.reference_mode,
        cfg.data.cameras,
        IMAGE,
        cfg.data.force_history_s,
        cfg.data.control_hz,
    )
    assert isinstance(policy.history(), JointTorqueHistory) and policy.direct
    env = sim.make_env(
        "usb_insertion", cameras=True, config=RecorderConfig.with_image_size(IMAGE).env
    )
    try:
        result = run_episode(
            env, policy, AgentConfig.from_run_config(cfg, time_limit_s=0.5), seed=100000
        )
    finally:
        env.close()
    assert result.reference_queries == 3
    # the largest joint torque the teacher received, N*m
    assert result.teacher_wrench_input_max_n > 0.0


@pytest.mark.slow
def test_fdl_eval_trains_and_runs_ta_vla_on_the_smoke_profile(tmp_path, capsys):
    from fdl.cli import main

    root, data = tmp_path / "runs", tmp_path / "data"
    assert (
        main(
            [
                "eval",
                "smoke",
                "tasks/usb_insertion",
                f"run.root={root}",
                f"data.root={data}",
                "deploy.time_limit_s=2.0",
                "--methods",
                "ta_vla",
                "--trials",
                "1",
            ]
        )
        == 0
    )
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["methods"] == ["ta_vla"]
    assert (root / "stage1" / "usb_insertion-default-smoke-ta_vla" / "metrics.json").is_file()
    metrics = json.loads(
        (root / "stage1" / "usb_insertion-default-smoke-ta_vla" / "metrics.json").read_text()
    )
    # stage 1 alone, executed directly
    assert np.isfinite(metrics["val/torque_loss"]) and not (root / "stage2").exists()
