"""Stage 1: the temporal teacher's API, cached prefix, force encoders, baselines, overfit and
checkpoint round trip."""

import pytest
import torch
from lightning import Trainer
from torch.utils.data import DataLoader

from fdl.config import compose
from fdl.conventions.normalizer import Normalizer
from fdl.models.force_encoders import CausalTCN, InstantForceEncoder
from fdl.models.language import InstructionTokenizer
from fdl.models.temporal_teacher import TemporalTeacher, random_batch
from fdl.models.vision import adaptive_pool_matrix
from fdl.stages.agnostic import load_teacher
from fdl.stages.teacher import (
    StepwiseMean,
    TeacherModule,
    open_loop_errors,
    report_steps,
    warmup_cosine,
)

VOCAB = InstructionTokenizer.from_instructions(
    ["Insert the USB plug into the socket.", "press the button"]
).vocab
TINY = [
    "model.d_model=16",
    "model.n_heads=2",
    "model.horizon=6",
    "model.vision_channels=[4,8]",
    "model.tcn.channels=8",
    "model.max_instruction_tokens=6",
    "data.image_size=16",
    "flow.sample_steps=3",
]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def tiny_cfg(*overlays, overrides=()):
    return compose(["smoke", *overlays], TINY + list(overrides))


def tiny_teacher(*overlays, overrides=(), seed=0) -> TemporalTeacher:
    torch.manual_seed(seed)
    cfg = tiny_cfg(*overlays, overrides=overrides)
    return TemporalTeacher.from_config(cfg, VOCAB, n_arms=1, n_cameras=len(cfg.data.cameras)).eval()


def batch_of(teacher, b=3, seed=0):
    return random_batch(teacher, b, image_size=16, generator=torch.Generator().manual_seed(seed))


def fitted_normalizer_state(n_arms=1, seed=0) -> dict:
    g = torch.Generator().manual_seed(seed)
    norm = Normalizer(10 * n_arms, 10 * n_arms, 6 * n_arms)
    norm.fit(
        torch.randn(64, 10 * n_arms, generator=g),
        torch.randn(64, 10 * n_arms, generator=g) * 0.01,
        torch.randn(64, 6 * n_arms, generator=g),
    )
    return norm.state_dict()


def test_tokenizer_is_deterministic_and_refuses_long_instructions():
    tok = InstructionTokenizer.from_instructions(["Press the Button!", "insert the plug"])
    assert tok.vocab == ["[PAD]", "[UNK]", "button", "insert", "plug", "press", "the"]
    ids, mask = tok.encode(["press the red button", ""], max_len=5)
    assert ids.tolist() == [[5, 6, 1, 2, 0], [0, 0, 0, 0, 0]] and mask.sum().item() == 4
    assert InstructionTokenizer(tok.vocab).encode(["press"], 2)[0].tolist() == [[5, 0]]
    with pytest.raises(ValueError, match="max_instruction_tokens"):
        tok.encode(["press the button now"], max_len=3)


def test_shapes_and_mode_contract():
    teacher = tiny_teacher()
    batch = batch_of(teacher)
    prefix = teacher.encode_prefix(batch["images"], batch["tokens"], batch["token_mask"])
    n = 2 * teacher.model_cfg.vision_tokens + teacher.model_cfg.max_instruction_tokens
    assert prefix.tokens.shape == (3, n, 16) and prefix.mask.shape == (3, n)
    assert torch.equal(prefix.mask[:, -6:], batch["token_mask"])
    x, tau = torch.randn(3, 6, 10), torch.rand(3)
    v = teacher.velocity(
        prefix, batch["state"], batch["force"], batch["force_mask"], x, tau, "conditioned"
    )
    assert v.shape == (3, 6, 10)
    assert teacher.velocity(prefix, batch["state"], None, None, x, tau, "agnostic").shape == (
        3,
        6,
        10,
    )
    history = (batch["force"], batch["force_mask"])
    assert teacher.sample(
        prefix, batch["state"], history, torch.randn(3, 6, 10), "conditioned"
    ).shape == (3, 6, 10)
    with pytest.raises(ValueError, match="agnostic"):
        teacher.sample(prefix, batch["state"], history, torch.randn(3, 6, 10), "agnostic")
    with pytest.raises(ValueError, match="conditioned"):
        teacher.sample(prefix, batch["state"], None, torch.randn(3, 6, 10), "conditioned")
    with pytest.raises(ValueError, match="mode"):
        teacher.sample(prefix, batch["state"], None, torch.randn(3, 6, 10), "reference")
    with pytest.raises(ValueError, match="eps"):
        teacher.sample(prefix, batch["state"], history, torch.randn(3, 5, 10), "conditioned")
    with pytest.raises(ValueError, match="uint8"):
        teacher.encode_prefix(batch["images"].float(), batch["tokens"], batch["token_mask"])
    assert teacher.pose_index.tolist() == list(range(9))
    assert (
        isinstance(teacher.normalizer, Normalizer)
        and "normalizer.action_std" in teacher.state_dict()
    )


def test_cached_prefix_equals_recomputed_prefix_bit_for_bit():
    teacher = tiny_teacher()
    batch = batch_of(teacher)
    history = (batch["force"], batch["force_mask"])
    eps = torch.randn(3, 6, 10, generator=torch.Generator().manual_seed(1))
    states = [batch["state"], batch["state"] + 0.5]
    cached = teacher.encode_prefix(batch["images"], batch["tokens"], batch["token_mask"])
    for mode, hist in (("conditioned", history), ("agnostic", None)):
        outs = []
        for state in states:
            reused = teacher.sample(cached, state, hist, eps, mode)
            fresh = teacher.sample(
                teacher.encode_prefix(batch["images"], batch["tokens"], batch["token_mask"]),
                state,
                hist,
                eps,
                mode,
            )
            assert torch.equal(reused, fresh)
            outs.append(reused)
        assert not torch.equal(outs[0], outs[1])  # the state is an input


def test_vision_pooling_matches_adaptive_average_pooling():
    for h, w, grid in [(8, 8, 4), (12, 12, 4), (7, 5, 3), (3, 3, 4)]:
        x = torch.randn(2, 5, h, w, dtype=torch.float64)
        ref = torch.nn.functional.adaptive_avg_pool2d(x, grid).flatten(2)
        assert torch.allclose(
            x.flatten(2) @ adaptive_pool_matrix(h, w, grid, torch.float64), ref, atol=1e-12
        )


def test_tcn_masks_padding_and_distinguishes_unavailable_from_zero():
    torch.manual_seed(0)
    tcn = CausalTCN(6, 16, channels=8, kernel_size=3, dilations=[1, 2, 4]).eval()
    assert tcn.receptive_field == 15
    force, mask = torch.randn(2, 11, 6), torch.ones(2, 11, dtype=torch.bool)
    mask[:, :4] = False
    out = tcn(force, mask)
    assert out.shape == (2, 16)
    garbage = force.clone()
    garbage[:, :4] = float("nan")  # padded steps are never read
    assert torch.equal(tcn(garbage, mask), out)
    earliest = force.clone()
    earliest[:, 4] += 1.0  # the oldest valid step reaches the output
    assert not torch.allclose(tcn(earliest, mask), out)
    zeros = torch.zeros(2, 11, 6)
    measured_zero = tcn(zeros, torch.ones(2, 11, dtype=torch.bool))
    unavailable = tcn(zeros, torch.zeros(2, 11, dtype=torch.bool))
    assert not torch.allclose(measured_zero, unavailable)
    bad = force.clone()
    bad[0, -1, 0] = float("inf")
    with pytest.raises(ValueError, match="NaN or inf"):
        tcn(bad, mask)
    inst = InstantForceEncoder(6, 16).eval()
    later = force.clone()
    later[:, :-1] += 3.0  # only the latest valid sample matters
    assert torch.equal(inst(later, mask), inst(force, mask))


@pytest.mark.parametrize(
    "baseline, kind", [("baselines/forcevla", "instant"), ("baselines/no_force_vla", "none")]
)
def test_baseline_teachers_build_and_run_from_config(baseline, kind):
    teacher = tiny_teacher(baseline)
    assert teacher.force_kind == kind
    batch = batch_of(teacher)
    prefix = teacher.encode_prefix(batch["images"], batch["tokens"], batch["token_mask"])
    eps = torch.randn(3, 6, 10, generator=torch.Generator().manual_seed(2))
    out = teacher.sample(
        prefix, batch["state"], (batch["force"], batch["force_mask"]), eps, "conditioned"
    )
    assert out.shape == (3, 6, 10) and torch.isfinite(out).all()
    other = (torch.randn_like(batch["force"]) * 5, torch.ones_like(batch["force_mask"]))
    changed = teacher.sample(prefix, batch["state"], other, eps, "conditioned")
    if kind == "none":
        assert teacher.force_encoder is None and teacher.null_force is None
        assert torch.equal(changed, out)  # the no_force_vla teacher ignores the wrench entirely
        assert torch.equal(teacher.sample(prefix, batch["state"], None, eps, "conditioned"), out)
    else:
        assert not torch.equal(changed, out)


def test_tiny_overfit_drives_the_flow_loss_down():
    from fdl.models.flow import flow_loss

    teacher = tiny_teacher(overrides=["model.d_model=32"]).train()
    batch = batch_of(teacher, b=2, seed=3)
    batch["action_mask"][:] = True

    def eval_loss():
        with torch.no_grad():
            return (
                sum(
                    flow_loss(teacher, batch, "conditioned", torch.Generator().manual_seed(s))
                    for s in range(8)
                )
                / 8
            )

    initial = eval_loss()
    opt = torch.optim.AdamW([p for _, p in teacher.theta_named_parameters()], lr=5e-3)
    torch.manual_seed(0)
    for _ in range(150):
        opt.zero_grad()
        flow_loss(teacher, batch, "conditioned").backward()
        opt.step()
    assert eval_loss() < 0.3 * initial


def test_warmup_cosine_schedule():
    assert warmup_cosine(0, 10, 100) == pytest.approx(0.1)
    assert warmup_cosine(9, 10, 100) == pytest.approx(1.0)
    assert warmup_cosine(10, 10, 100) == pytest.approx(1.0)
    assert warmup_cosine(55, 10, 100) == pytest.approx(0.5)
    assert warmup_cosine(100, 10, 100) == pytest.approx(0.0) and warmup_cosine(
        500, 10, 100
    ) == pytest.approx(0.0)


def test_stepwise_mean_counts_valid_entries_only():
    metric = StepwiseMean(3)
    mask = torch.tensor([[True, True, False], [True, False, False]])
    metric.update(torch.tensor([[1.0, 2.0, 9.0], [3.0, 4.0, 9.0]]), mask)
    overall, curve = metric.compute()
    assert overall.item() == pytest.approx(2.0)
    assert curve[:2].tolist() == [2.0, 2.0] and torch.isnan(curve[2])
    assert report_steps(50) == [1, 25, 50] and report_steps(1) == [1]


def test_open_loop_errors_in_absolute_coordinates():
    norm = Normalizer(10, 10, 6)
    norm.load_state_dict(fitted_normalizer_state())
    state = norm.normalize_states(torch.tensor([[0.3, 0.1, 0.5, 1, 0, 0, 0, 1, 0, 0.04]]))
    rel = torch.zeros(1, 2, 10)
    rel[..., 3], rel[..., 7] = 1.0, 1.0  # identity rotation
    target = rel.clone()
    target[0, 1, 0] = 0.002  # 2 mm
    c, s = torch.cos(torch.tensor(0.1)), torch.sin(torch.tensor(0.1))
    target[0, 1, 3:9] = torch.tensor([c, s, 0, -s, c, 0])  # 0.1 rad about z
    trans, rot = open_loop_errors(
        norm, 1, state, norm.normalize_actions(rel), norm.normalize_actions(target)
    )
    assert trans.shape == (1, 2) and rot.shape == (1, 2)
    assert trans[0, 0] < 1e-2 and rot[0, 0] < 1e-2
    assert trans[0, 1].item() == pytest.approx(2.0, abs=1e-3)
    assert rot[0, 1].item() == pytest.approx(0.1 * 180 / torch.pi, abs=1e-2)


def test_teacher_module_trains_logs_and_round_trips_a_weights_only_checkpoint(tmp_path):
    cfg = tiny_cfg(
        overrides=["stage1.max_steps=2", "stage1.warmup_steps=1", "trainer.eval_batches=1"]
    )
    torch.manual_seed(0)
    module = TeacherModule(
        cfg, VOCAB, n_arms=1, n_cameras=2, normalizer_state=fitted_normalizer_state()
    )
    batches = [batch_of(module.teacher, b=2, seed=s) for s in range(2)]
    batches[0]["action_mask"][:] = True  # the eval batch reaches every chunk step
    trainer = Trainer(
        max_steps=2,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        limit_val_batches=2,
        default_root_dir=tmp_path,
    )
    trainer.fit(module, DataLoader(batches, batch_size=None), DataLoader(batches, batch_size=None))
    metrics = trainer.callback_metrics
    for key in (
        "train/flow_loss",
        "val/flow_loss",
        "val/translation_error_mm",
        "val/rotation_error_deg",
        "val/translation_error_mm_step1",
        "val/translation_error_mm_step3",
        "val/rotation_error_deg_step6",
    ):
        assert key in metrics and torch.isfinite(metrics[key]), key
    path = tmp_path / "stage1.ckpt"
    trainer.save_checkpoint(path)
    ckpt = torch.load(path, weights_only=True)
    assert (
        ckpt["hyper_parameters"]["vocab"] == VOCAB
        and ckpt["fdl_stage"] == 1
        and module.vocab == VOCAB
    )
    assert isinstance(ckpt["hyper_parameters"]["cfg"], dict)
    reloaded = TeacherModule.load_from_checkpoint(path)
    state, again = module.state_dict(), reloaded.state_dict()
    assert state.keys() == again.keys() and all(torch.equal(state[k], again[k]) for k in state)
    teacher = load_teacher(path)
    assert teacher.trained_stage == 1 and not teacher.training and bool(teacher.normalizer.fitted)
    assert teacher.vocab == VOCAB and teacher.spec() == ckpt["teacher_spec"]
    b = batches[0]
    eps = torch.randn(2, 6, 10, generator=torch.Generator().manual_seed(0))
    # same kernels as the frozen copy (CPU GEMM paths differ in the last bit)
    module.teacher.eval().requires_grad_(False)
    outs = [
        t.sample(
            t.encode_prefix(b["images"], b["tokens"], b["token_mask"]),
            b["state"],
            (b["force"], b["force_mask"]),
            eps,
            "conditioned",
        )
        for t in (module.teacher, teacher)
    ]
    assert torch.equal(outs[0], outs[1])
    with pytest.raises(ValueError, match="stage 2"):
        load_teacher(path, require_agnostic=True)
