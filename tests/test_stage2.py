"""Stage 2: the force-agnostic mode (null token + pose adapter) trained on a frozen teacher."""

import pytest
import torch
from lightning import Callback, Trainer
from torch.utils.data import DataLoader

from fdl.config import compose
from fdl.conventions.normalizer import Normalizer
from fdl.models.language import InstructionTokenizer
from fdl.models.temporal_teacher import random_batch
from fdl.stages.agnostic import AgnosticModule, load_teacher
from fdl.stages.teacher import TeacherModule

VOCAB = InstructionTokenizer.from_instructions(["insert the usb plug"]).vocab
TINY = [
    "model.d_model=16",
    "model.n_heads=2",
    "model.horizon=6",
    "model.vision_channels=[4,8]",
    "model.tcn.channels=8",
    "model.max_instruction_tokens=4",
    "data.image_size=16",
    "flow.sample_steps=3",
    "trainer.eval_batches=1",
    "adapter.rank=4",
]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def tiny_cfg(*overlays, overrides=()):
    return compose(["smoke", *overlays], TINY + list(overrides))


def normalizer_state() -> dict:
    g = torch.Generator().manual_seed(0)
    norm = Normalizer(10, 10, 6)
    norm.fit(
        torch.randn(64, 10, generator=g),
        torch.randn(64, 10, generator=g) * 0.01,
        torch.randn(64, 6, generator=g),
    )
    return norm.state_dict()


def trainer(tmp_path, steps, callbacks=()) -> Trainer:
    return Trainer(
        max_steps=steps,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        limit_val_batches=1,
        default_root_dir=tmp_path,
        callbacks=list(callbacks),
    )


def batches(teacher, n=2, b=2):
    out = [
        random_batch(teacher, b, image_size=16, generator=torch.Generator().manual_seed(10 + s))
        for s in range(n)
    ]
    out[0]["action_mask"][:] = True  # the eval batch reaches every chunk step
    return out


def stage1_checkpoint(tmp_path, *overlays, overrides=()) -> tuple[str, TeacherModule]:
    """A (briefly trained) stage-1 checkpoint written by Lightning."""
    torch.manual_seed(0)
    module = TeacherModule(
        tiny_cfg(*overlays, overrides=overrides),
        VOCAB,
        n_arms=1,
        n_cameras=2,
        normalizer_state=normalizer_state(),
    )
    data = batches(module.teacher)
    t = trainer(tmp_path, 2)
    t.fit(module, DataLoader(data, batch_size=None), DataLoader(data, batch_size=None))
    path = tmp_path / "stage1.ckpt"
    t.save_checkpoint(path)
    return str(path), module


def inputs(teacher, seed=0):
    b = random_batch(teacher, 3, image_size=16, generator=torch.Generator().manual_seed(seed))
    prefix = teacher.encode_prefix(b["images"], b["tokens"], b["token_mask"])
    g = torch.Generator().manual_seed(seed + 1)
    return b, prefix, torch.randn(3, 6, 10, generator=g), torch.rand(3, generator=g)


class AssertTeacherFrozen(Callback):
    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        assert not any(m.training for m in pl_module.teacher.modules()), (
            "the frozen teacher must stay in eval mode"
        )
        self.seen = getattr(self, "seen", 0) + 1


def test_stage2_trains_phi_only_and_round_trips(tmp_path):
    path, stage1 = stage1_checkpoint(tmp_path, overrides=["model.dropout=0.1"])
    module = AgnosticModule(
        tiny_cfg(overrides=["model.dropout=0.1", "stage2.warmup_steps=1"]), teacher_ckpt=path
    )
    phi = {n for n, _ in module.teacher.phi_named_parameters()}
    assert phi == {"null_force", "adapter.w_in.weight", "adapter.w_out.weight"}
    assert all(p.requires_grad == (n in phi) for n, p in module.teacher.named_parameters())
    stage1_state = {k.removeprefix("teacher."): v for k, v in stage1.state_dict().items()}
    before = {k: v.clone() for k, v in module.teacher.state_dict().items()}
    # theta from stage 1
    assert all(torch.equal(before[k], stage1_state[k]) for k in before if k not in phi)
    assert torch.count_nonzero(before["adapter.w_out.weight"]) == 0

    data = batches(module.teacher)
    frozen = AssertTeacherFrozen()
    t = trainer(tmp_path, 3, [frozen])
    t.fit(module, DataLoader(data, batch_size=None), DataLoader(data, batch_size=None))
    assert frozen.seen == 3
    after = module.teacher.state_dict()
    for k in before:
        if k in phi:
            assert not torch.equal(before[k], after[k]), f"phi {k} did not train"
        else:
            assert torch.equal(before[k], after[k]), f"theta {k} changed"
    for key in (
        "train/flow_loss",
        "val/flow_loss",
        "val/flow_loss_conditioned",
        "val/translation_error_mm",
        "val/rotation_error_deg_step6",
    ):
        assert key in t.callback_metrics and torch.isfinite(t.callback_metrics[key]), key

    ckpt_path = tmp_path / "stage2.ckpt"
    t.save_checkpoint(ckpt_path)
    ckpt = torch.load(ckpt_path, weights_only=True)
    assert ckpt["fdl_stage"] == 2 and ckpt["teacher_source"] == path
    (tmp_path / "stage1.ckpt").unlink()  # a stage-2 checkpoint stands alone
    reloaded = AgnosticModule.load_from_checkpoint(ckpt_path)
    teacher = load_teacher(ckpt_path, require_agnostic=True)
    assert AgnosticModule.load_teacher is load_teacher and teacher.trained_stage == 2
    for other in (reloaded.teacher.state_dict(), teacher.state_dict()):
        assert other.keys() == after.keys() and all(torch.equal(after[k], other[k]) for k in after)
    assert bool(teacher.normalizer.fitted) and not teacher.training
    assert not any(p.requires_grad for p in teacher.parameters())


def test_adapter_is_inactive_in_conditioned_mode_and_identity_at_init(tmp_path):
    path, _ = stage1_checkpoint(tmp_path)
    teacher = AgnosticModule(tiny_cfg(), teacher_ckpt=path).teacher
    b, prefix, x, tau = inputs(teacher)
    s, f, m = b["state"], b["force"], b["force_mask"]
    # at initialisation (W_out = 0) the agnostic mode is the conditioned network with the null
    # token in the force slot
    null = teacher.null_force.expand(3, -1)
    agnostic = teacher.velocity(prefix, s, None, None, x, tau, "agnostic")
    assert torch.equal(
        agnostic, teacher.velocity_with_token(prefix, s, null, x, tau, adapter=False)
    )
    eps = torch.randn(3, 6, 10, generator=torch.Generator().manual_seed(7))
    chunk = teacher.sample(prefix, s, None, eps, "agnostic")
    # the null token is not a measured zero wrench history
    zeros = (torch.zeros_like(f), torch.ones_like(m))
    assert not torch.allclose(teacher.sample(prefix, s, zeros, eps, "conditioned"), chunk)
    assert not torch.allclose(teacher.velocity(prefix, s, *zeros, x, tau, "conditioned"), agnostic)

    conditioned = teacher.velocity(prefix, s, f, m, x, tau, "conditioned")
    with torch.no_grad():
        teacher.adapter.w_out.weight.normal_()
    # adapter off
    assert torch.equal(teacher.velocity(prefix, s, f, m, x, tau, "conditioned"), conditioned)
    moved = teacher.velocity(prefix, s, None, None, x, tau, "agnostic")
    assert not torch.allclose(moved[..., :9], agnostic[..., :9])  # adapter on: pose channels move
    assert torch.equal(moved[..., 9:], agnostic[..., 9:])  # the gripper channel never does

    # the architecture comes from the stage-1 checkpoint; a differing run config is
    # reported, not silently used
    with pytest.warns(UserWarning, match="flow.sample_steps"):
        other = AgnosticModule(
            tiny_cfg(overrides=["flow.sample_steps=5", "adapter.rank=2"]), teacher_ckpt=path
        )
    assert other.teacher.flow_cfg.sample_steps == 3 and other.teacher.adapter.w_in.out_features == 2


def test_no_force_teacher_stage2_trains_the_adapter_only(tmp_path):
    path, _ = stage1_checkpoint(tmp_path, "baselines/no_force_vla")
    module = AgnosticModule(tiny_cfg("baselines/no_force_vla"), teacher_ckpt=path)
    assert module.teacher.null_force is None
    assert {n for n, _ in module.teacher.phi_named_parameters()} == {
        "adapter.w_in.weight",
        "adapter.w_out.weight",
    }
    b, prefix, x, tau = inputs(module.teacher)
    assert torch.equal(
        module.teacher.velocity(prefix, b["state"], None, None, x, tau, "agnostic"),
        module.teacher.velocity(
            prefix, b["state"], b["force"], b["force_mask"], x, tau, "conditioned"
        ),
    )
    opt = module.configure_optimizers()["optimizer"]
    assert sum(len(g["params"]) for g in opt.param_groups) == 2


def test_agnostic_module_refuses_a_missing_or_foreign_checkpoint(tmp_path):
    with pytest.raises(FileNotFoundError):
        AgnosticModule(tiny_cfg(), teacher_ckpt=str(tmp_path / "nope.ckpt"))
    torch.save({"state_dict": {}}, tmp_path / "foreign.ckpt")
    with pytest.raises(ValueError, match="teacher_spec"):
        load_teacher(tmp_path / "foreign.ckpt")
    with pytest.raises(ValueError, match="teacher_ckpt"):
        AgnosticModule(tiny_cfg())
