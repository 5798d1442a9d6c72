"""The correction student (docs/architecture.md sec. 4, Eq. 11-13): shapes, force masking, batched
two-pass Phi, overfit."""

import pytest
import torch

from fdl.config.schema import StudentConfig
from fdl.models.correction_student import CorrectionStudent, count_parameters, random_inputs
from fdl.models.prefix import Prefix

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


def test_two_arms_delay_output_ignores_either_arms_wrench_and_the_force_output_feels_each():
    student = make_student(n_arms=2)
    x = random_inputs(student, 4, generator=torch.Generator().manual_seed(3))
    d_f, d_d = student(**x)
    for arm in (0, 1):
        force = x["force"].clone()
        # only this arm's wrench
        force[..., 6 * arm : 6 * arm + 6] = force[..., 6 * arm : 6 * arm + 6] * -3.0 + 5.0
        d_f2, d_d2 = student(**dict(x, force=force))
        assert torch.equal(d_d, d_d2)
        assert (d_f - d_f2).abs().amax(dim=(1, 2)).min() > 1e-4


def test_delay_output_ignores_the_wrench_history_and_the_force_output_does_not():
    student = make_student()
    x = random_inputs(student, 4, generator=torch.Generator().manual_seed(2))
    d_f, d_d = student(**x)
    other = dict(
        x,
        force=x["force"] * -3.0 + 5.0 * x["force_mask"][..., None],
        force_mask=torch.ones_like(x["force_mask"]),
    )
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
        student(
            **dict(
                x,
                force=torch.full_like(x["force"], float("nan")),
                force_mask=torch.ones_like(x["force_mask"]),
            )
        )


def test_single_head_predicts_the_sum_from_the_all_token_pass():
    student = make_student(heads="single")
    assert student.delay_head is None
    x = random_inputs(student, 3, generator=torch.Generator().manual_seed(5))
    total, zeros = student(**x)
    assert total.shape == (3, 5, 9) and torch.equal(zeros, torch.zeros_like(total))
    changed, _ = student(
        **dict(x, force=x["force"] + 1.0, force_mask=torch.ones_like(x["force_mask"]))
    )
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


# --- the fused inference path (CorrectionStudent.compile_inference) -------------------------------
@pytest.mark.parametrize("heads", ["separate", "single"])
def test_fused_inference_path_matches_the_module_path(heads):
    for n_arms, batch, history, n_context in (
        (1, 1, 11, 48),
        (2, 3, 5, 8),
        (1, 2, 1, 3),
        (1, 1, 20, 8),
    ):
        student = make_student(n_arms=n_arms, heads=heads)
        x = random_inputs(
            student,
            batch,
            n_context=n_context,
            history=history,
            generator=torch.Generator().manual_seed(history),
        )
        reference = student(**x)  # the module-by-module path
        fused_student = student.compile_inference()
        for context in (torch.inference_mode, torch.no_grad, torch.enable_grad):
            with context():
                fused = fused_student(**x)
            for a, b in zip(reference, fused, strict=True):
                assert a.shape == b.shape and not b.requires_grad
                torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)
        if heads == "single":
            assert torch.equal(fused[1], torch.zeros_like(fused[1]))


def test_forward_is_always_the_module_path():
    student = make_student()
    x = random_inputs(student, 2, generator=torch.Generator().manual_seed(5))
    with torch.inference_mode():
        d_f, d_d = student(**x)
    d_f_grad, d_d_grad = student(**x)
    assert torch.equal(d_f, d_f_grad) and torch.equal(d_d, d_d_grad)


def test_fused_path_keeps_the_exact_properties_and_the_errors():
    student = make_student()
    fused_student = student.compile_inference()
    x = random_inputs(student, 4, generator=torch.Generator().manual_seed(7))
    other = dict(
        x,
        force=x["force"] * -3.0 + 5.0 * x["force_mask"][..., None],
        force_mask=torch.ones_like(x["force_mask"]),
    )
    mask = x["context"].mask.clone()
    mask[:, 0], mask[:, -1] = True, False
    tokens = x["context"].tokens.clone()
    with torch.inference_mode():
        d_f, d_d = fused_student(**x)
        d_f2, d_d2 = fused_student(**other)
        assert torch.equal(d_d, d_d2)  # the delay pass never sees the wrench history, bitwise
        assert (d_f - d_f2).abs().amax(dim=(1, 2)).min() > 1e-4
        a = fused_student(**dict(x, context=Prefix(tokens, mask)))
        tokens[:, -1] = 1e3  # a padded prefix token's content is never read
        b = fused_student(**dict(x, context=Prefix(tokens, mask)))
        assert all(torch.equal(u, v) for u, v in zip(a, b, strict=True))
        # non-finite values at padded history steps are ignored, as in CausalTCN
        padded = ~x["force_mask"]
        assert padded.any()
        nan_pad = x["force"].masked_fill(padded[..., None], float("nan"))
        assert all(
            torch.equal(u, v)
            for u, v in zip(
                fused_student(**x), fused_student(**dict(x, force=nan_pad)), strict=True
            )
        )
        with pytest.raises(ValueError, match="at least one valid"):
            fused_student(**dict(x, context=Prefix(tokens, torch.zeros_like(mask))))
        with pytest.raises(ValueError, match="reference"):
            fused_student(**dict(x, reference=x["reference"][:, :3]))
        with pytest.raises(ValueError, match="NaN"):
            fused_student(
                **dict(
                    x,
                    force=torch.full_like(x["force"], float("nan")),
                    force_mask=torch.ones_like(padded),
                )
            )
        with pytest.raises(ValueError, match="force_mask"):
            fused_student(**dict(x, force_mask=x["force_mask"].float()))


def test_a_compiled_student_is_a_snapshot_of_the_weights_and_their_dtype():
    student = make_student()
    x = random_inputs(student, 2, generator=torch.Generator().manual_seed(8))
    before = student.compile_inference()
    expected = student(**x)
    opt = torch.optim.Adam(student.parameters(), lr=1e-2)
    student.train()
    opt.zero_grad()
    sum(out.square().mean() for out in student(**x)).backward()
    opt.step()
    student.eval()
    for a, b in zip(expected, before(**x), strict=True):  # the snapshot does not follow the update
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)
    for a, b in zip(student(**x), student.compile_inference()(**x), strict=True):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)
    student.double()
    x64 = {
        k: (v.double() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in x.items()
    }
    x64["context"] = Prefix(x["context"].tokens.double(), x["context"].mask)
    for a, b in zip(student(**x64), student.compile_inference()(**x64), strict=True):
        assert b.dtype == torch.float64
        torch.testing.assert_close(b, a)


def test_parameters_made_under_inference_mode_compile():
    with torch.inference_mode():
        student = CorrectionStudent(StudentConfig(), n_arms=1, d_prefix=D_PREFIX).eval()
        x = random_inputs(student, 2, generator=torch.Generator().manual_seed(9))
        for a, b in zip(student(**x), student.compile_inference()(**x), strict=True):
            torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)
