"""The correction student (docs/architecture.md sec. 4, Eq. 11-13): shapes, force masking, batched two-pass Phi, overfit."""

import pytest
import torch

from fdl.config.schema import StudentConfig
from fdl.models.prefix import Prefix
from fdl.models.student import CorrectionStudent, count_parameters, random_inputs

D_PREFIX = 32


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def make_student(seed=0, n_arms=1, **overrides) -> CorrectionStudent:
    torch.manual_seed(seed)
    return CorrectionStudent(StudentConfig(**overrides), n_arms=n_arms, d_prefix=D_PREFIX).eval()


def test_shapes_parameter_count_and_spec_round_trip():
    for n_arms in (1, 2):
        student = make_student(n_arms=n_arms)
        x = random_inputs(student, 3, generator=torch.Generator().manual_seed(0))
        d_f, d_d = student(**x)
        assert d_f.shape == d_d.shape == (3, 5, 9 * n_arms)
        assert torch.isfinite(d_f).all() and torch.isfinite(d_d).all()
    student = make_student()
    n = count_parameters(student)
    print(f"CorrectionStudent d_model=64, 1 arm, d_prefix={D_PREFIX}: {n} parameters")
    assert 50_000 < n < 500_000 and count_parameters(student, trainable_only=True) == n
    rebuilt = CorrectionStudent(**student.spec())
    rebuilt.load_state_dict(student.state_dict())
    x = random_inputs(student, 2, generator=torch.Generator().manual_seed(1))
    assert all(torch.equal(a, b) for a, b in zip(student(**x), rebuilt(**x), strict=True))


def test_delay_output_ignores_the_wrench_history_and_the_force_output_does_not():
    student = make_student()
    x = random_inputs(student, 4, generator=torch.Generator().manual_seed(2))
    d_f, d_d = student(**x)
    other = dict(x, force=x["force"] * -3.0 + 5.0 * x["force_mask"][..., None],
                 force_mask=torch.ones_like(x["force_mask"]))
    d_f2, d_d2 = student(**other)
    assert torch.equal(d_d, d_d2)
    assert (d_f - d_f2).abs().amax(dim=(1, 2)).min() > 1e-4  # every sample's force correction moved
    # no gradient from the delay output reaches the force encoder
    student.zero_grad()
    student(**x)[1].square().sum().backward()
    assert all(p.grad is None or not p.grad.any() for p in student.force_encoder.parameters())
    assert student.delay_head.weight.grad.abs().sum() > 0


def test_batched_two_pass_equals_two_separate_passes():
    student = make_student()
    x = random_inputs(student, 5, generator=torch.Generator().manual_seed(3))
    batched, separate = student(**x), student.forward_separate(**x)
    for a, b in zip(batched, separate, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    # the delay pass alone, by hand: tokens with the force slot masked
    tokens = student.tokens(**x)
    masked, keys = student.mask_force(tokens)
    assert not keys[:, student.force_slot].any() and keys.sum() == keys.numel() - keys.shape[0]
    by_hand = student.delay_head(student.phi(masked, keys)).view_as(batched[1])
    torch.testing.assert_close(by_hand, batched[1], rtol=1e-5, atol=1e-6)


def test_context_padding_is_never_read_and_an_empty_context_is_an_error():
    student = make_student()
    x = random_inputs(student, 2, generator=torch.Generator().manual_seed(4))
    mask = x["context"].mask.clone()
    mask[:, 0], mask[:, -1] = True, False
    tokens = x["context"].tokens.clone()
    a = student(**dict(x, context=Prefix(tokens, mask)))
    tokens[:, -1] = 1e3  # a padded token's content
    b = student(**dict(x, context=Prefix(tokens, mask)))
    assert all(torch.equal(u, v) for u, v in zip(a, b, strict=True))
    with pytest.raises(ValueError, match="at least one valid"):
        student(**dict(x, context=Prefix(tokens, torch.zeros_like(mask))))
    with pytest.raises(ValueError, match="reference"):
        student(**dict(x, reference=x["reference"][:, :3]))
    with pytest.raises(ValueError, match="NaN"):
        student(**dict(x, force=torch.full_like(x["force"], float("nan")), force_mask=torch.ones_like(x["force_mask"])))


def test_single_head_predicts_the_sum_from_the_all_token_pass():
    student = make_student(heads="single")
    assert student.delay_head is None
    x = random_inputs(student, 3, generator=torch.Generator().manual_seed(5))
    total, zeros = student(**x)
    assert total.shape == (3, 5, 9) and torch.equal(zeros, torch.zeros_like(total))
    changed, _ = student(**dict(x, force=x["force"] + 1.0, force_mask=torch.ones_like(x["force_mask"])))
    assert not torch.allclose(total, changed)
    assert count_parameters(student) < count_parameters(make_student())


def test_config_validation():
    with pytest.raises(ValueError, match="heads"):
        StudentConfig(heads="double")
    with pytest.raises(ValueError, match="divisible"):
        StudentConfig(d_model=30, n_heads=4)
    with pytest.raises(KeyError, match="contxt_tokens"):
        StudentConfig.from_mapping({"contxt_tokens": 2})
    assert StudentConfig.from_mapping({"tcn_dilations": [1, 2]}).tcn_dilations == (1, 2)


def test_tiny_overfit_on_four_fixed_samples():
    student = make_student(seed=0).train()
    g = torch.Generator().manual_seed(6)
    x = random_inputs(student, 4, generator=g)
    target_f, target_d = torch.randn(4, 5, 9, generator=g), torch.randn(4, 5, 9, generator=g)
    opt = torch.optim.Adam(student.parameters(), lr=3e-3)

    def loss_fn():
        d_f, d_d = student(**x)
        return (d_f - target_f).square().mean() + (d_d - target_d).square().mean()

    with torch.no_grad():
        initial = float(loss_fn())
    for _ in range(100):
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        opt.step()
    with torch.no_grad():
        final = float(loss_fn())
    assert final < 0.01 * initial, (initial, final)


# --- the fused inference path (eval mode without autograd) ---------------------------------------------------------
def _fused_ran(student) -> bool:
    return student.__dict__.get("_fused") is not None


@pytest.mark.parametrize("heads", ["separate", "single"])
def test_fused_inference_path_matches_the_module_path(heads):
    for n_arms, batch, history, n_context in ((1, 1, 11, 48), (2, 3, 5, 8), (1, 2, 1, 3), (1, 1, 20, 8)):
        student = make_student(n_arms=n_arms, heads=heads)
        x = random_inputs(student, batch, n_context=n_context, history=history,
                          generator=torch.Generator().manual_seed(history))
        reference = student(**x)  # autograd on: the module-by-module path
        assert not _fused_ran(student)
        for context in (torch.inference_mode, torch.no_grad):
            with context():
                fused = student(**x)
            assert _fused_ran(student)
            for a, b in zip(reference, fused, strict=True):
                assert a.shape == b.shape
                torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)
        if heads == "single":
            assert torch.equal(fused[1], torch.zeros_like(fused[1]))


def test_fused_path_keeps_the_exact_properties_and_the_errors():
    student = make_student()
    x = random_inputs(student, 4, generator=torch.Generator().manual_seed(7))
    other = dict(x, force=x["force"] * -3.0 + 5.0 * x["force_mask"][..., None],
                 force_mask=torch.ones_like(x["force_mask"]))
    mask = x["context"].mask.clone()
    mask[:, 0], mask[:, -1] = True, False
    tokens = x["context"].tokens.clone()
    with torch.inference_mode():
        d_f, d_d = student(**x)
        d_f2, d_d2 = student(**other)
        assert torch.equal(d_d, d_d2)  # the delay pass never sees the wrench history, bitwise
        assert (d_f - d_f2).abs().amax(dim=(1, 2)).min() > 1e-4
        a = student(**dict(x, context=Prefix(tokens, mask)))
        tokens[:, -1] = 1e3  # a padded prefix token's content is never read
        b = student(**dict(x, context=Prefix(tokens, mask)))
        assert all(torch.equal(u, v) for u, v in zip(a, b, strict=True))
        # non-finite values at padded history steps are ignored, as in CausalTCN
        padded = ~x["force_mask"]
        assert padded.any()
        nan_pad = x["force"].masked_fill(padded[..., None], float("nan"))
        assert all(torch.equal(u, v) for u, v in zip(student(**x), student(**dict(x, force=nan_pad)), strict=True))
        with pytest.raises(ValueError, match="at least one valid"):
            student(**dict(x, context=Prefix(tokens, torch.zeros_like(mask))))
        with pytest.raises(ValueError, match="reference"):
            student(**dict(x, reference=x["reference"][:, :3]))
        with pytest.raises(ValueError, match="NaN"):
            student(**dict(x, force=torch.full_like(x["force"], float("nan")), force_mask=torch.ones_like(padded)))
        with pytest.raises(ValueError, match="force_mask"):
            student(**dict(x, force_mask=x["force_mask"].float()))
    assert _fused_ran(student)


def test_fused_weights_follow_parameter_updates_loads_and_dtype_changes():
    import copy

    student = make_student()
    x = random_inputs(student, 2, generator=torch.Generator().manual_seed(8))

    def check(model, inputs):
        model.eval()
        reference = model(**inputs)
        with torch.inference_mode():
            fused = model(**inputs)
        for a, b in zip(reference, fused, strict=True):
            torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)

    check(student, x)
    opt = torch.optim.Adam(student.parameters(), lr=1e-2)  # in-place updates bump the version counters
    for _ in range(2):
        student.train()
        opt.zero_grad()
        sum(out.square().mean() for out in student(**x)).backward()
        opt.step()
    check(student, x)
    student.load_state_dict(make_student(seed=1).state_dict())
    check(student, x)
    student.double()
    check(student, {k: (v.double() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in x.items()}
          | {"context": Prefix(x["context"].tokens.double(), x["context"].mask)})
    assert copy.deepcopy(student).__dict__["_fused"] is None  # derived state is never copied or pickled


def test_parameters_made_under_inference_mode_use_the_module_path():
    with torch.inference_mode():
        student = CorrectionStudent(StudentConfig(), n_arms=1, d_prefix=D_PREFIX).eval()
        x = random_inputs(student, 2, generator=torch.Generator().manual_seed(9))
        d_f, d_d = student(**x)  # inference tensors have no version counter: no fused weights
    assert student.fused() is None and d_f.shape == d_d.shape == (2, 5, 9)
