"""The deployment executor on hand-built timelines (docs/architecture.md sec. 4
"Executor", paper Sec. III-E).

A fake normalizer (set directly), analytic chunks (+1 cm per step in x) and an explicit clock: which
result and step run at each tick, holding, expiry, pairing across a reference update, ready times,
clipping, variants, and that a perfect student reproduces the teacher's force-conditioned action.
"""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from fdl.conventions.layout import PER_ARM, pose_indices, to_absolute
from fdl.conventions.normalizer import Normalizer
from fdl.conventions.rotations import rotation_angle, six_d_to_matrix
from fdl.conventions.timing import interpolate_chunk, timing_features
from fdl.deploy import CorrectionClip, Executor, ExecutorConfig, Reference
from fdl.deploy.executor import CLIP_KEYS, commands
from fdl.methods import METHODS, method
from fdl.models.prefix import Prefix
from fdl.targets.paired import alignment, delay_target, force_target

F_A = 30.0
K = 5
H = 20
EYE6 = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]  # identity rotation as 6D (first two columns)


def make_normalizer(n_arms=1, mean=None, std=None) -> Normalizer:
    d = PER_ARM * n_arms
    norm = Normalizer(d, d, 6 * n_arms)
    if mean is not None:
        norm.action_mean.copy_(torch.as_tensor(mean))
    if std is not None:
        norm.action_std.copy_(torch.as_tensor(std))
    norm.fitted.fill_(True)
    return norm


def x_chunk(n_arms=1, step_m=0.01, gripper=0.5, horizon=H) -> torch.Tensor:
    """(H, 10A) raw = normalized (identity normalizer): +step_m per step in x, identity
    rotation, fixed gripper."""
    per_arm = torch.zeros(horizon, n_arms, PER_ARM, dtype=torch.float64)
    per_arm[..., 0] = step_m * torch.arange(horizon, dtype=torch.float64)[:, None]
    per_arm[..., 3:9] = torch.tensor(EYE6, dtype=torch.float64)
    per_arm[..., 9] = gripper
    return per_arm.flatten(-2)


def rotation(rotvec) -> torch.Tensor:
    return torch.from_numpy(Rotation.from_rotvec(rotvec).as_matrix())


def context() -> Prefix:
    return Prefix(torch.zeros(1, 3, 8), torch.ones(1, 3, dtype=torch.bool))


def reference(t_k, pos=(0.0, 0.0, 0.0), rotvec=(0.0, 0.0, 0.0), chunk=None, n_arms=1) -> Reference:
    pos = torch.tensor(pos, dtype=torch.float64).reshape(1, 3).expand(n_arms, 3).clone()
    rot = rotation(rotvec)[None].expand(n_arms, 3, 3).clone()
    return Reference(x_chunk(n_arms) if chunk is None else chunk, pos, rot, t_k, context())


def corrections(value_f=0.0, value_d=0.0, n_arms=1, translation_only=True):
    d_force = torch.zeros(K, 9 * n_arms, dtype=torch.float64)
    d_delay = torch.zeros_like(d_force)
    cols = [a * 9 + i for a in range(n_arms) for i in (range(3) if translation_only else range(9))]
    d_force[:, cols], d_delay[:, cols] = value_f, value_d
    return d_force, d_delay


def executor(n_arms=1, normalizer=None, **config) -> Executor:
    """No clipping unless bounds are given (timelines move by centimetres)."""
    cfg = ExecutorConfig(
        k_steps=K, image_hz=F_A, **{**dict.fromkeys(CLIP_KEYS, math.inf), **config}
    )
    return Executor(cfg, normalizer or make_normalizer(n_arms), n_arms)


def expected_reference_command(ref: Reference, t, norm: Normalizer, n_arms=1):
    vec = interpolate_chunk(
        ref.chunk.double(), ref.query_time, torch.tensor([t], dtype=torch.float64), F_A
    )[0]
    raw = vec * norm.action_std.double() + norm.action_mean.double()
    return to_absolute(ref.state_pos.double(), ref.state_rot.double(), raw, n_arms)


# --- which result and step run at each tick -------------------------------------------------------


def run_timeline(ex: Executor, events):
    """events: (t, "start", name, latency, result) | (t, "ref", name, Reference, ready) | (t,
    "cmd", expected)."""
    names, refs, rows = {}, {}, []
    for event in sorted(events, key=lambda e: e[0]):
        t, kind = event[0], event[1]
        if kind == "ref":
            refs[event[2]] = ex.submit_reference(event[3], event[4])
        elif kind == "start":
            q = ex.start_student_query(t)
            names[q.id] = event[2]
            assert ex.complete_student_query(q.id, event[4], t + event[3])
        else:
            cmd = ex.command(t)
            got = None if cmd is None else (cmd.source, names.get(cmd.query_id), cmd.step)
            rows.append((t, got, event[2]))
    return rows, names, refs


def test_selection_table_most_recently_started_complete_result_and_its_step():
    ex = executor()
    res = corrections(0.1, 0.0)
    events = [
        (0.0, "ref", "R0", reference(0.0), 0.19),
        (0.20, "start", "q0", 0.003, res),  # ready 0.203
        (0.21, "start", "q1", 0.040, res),  # slow: ready 0.25
        (0.22, "start", "q2", 0.005, res),  # ready 0.225
    ]
    table = [  # (t, (source, query, j)) -- j is the latest t_j = t_start + (j-1)/30 <= t
        (0.18, None),  # no reference yet: the loop holds the robot
        (0.19, ("reference", None, None)),  # reference ready, no student result yet
        (0.20, ("reference", None, None)),  # q0 started, not ready
        (0.203, ("student", "q0", 1)),
        (0.215, ("student", "q0", 1)),  # q1 started later but is not ready
        (0.224, ("student", "q0", 1)),
        (0.225, ("student", "q2", 1)),  # q2 ready: the most recently started complete result
        (0.25, ("student", "q2", 1)),  # q1 becomes ready but started before q2
        (0.22 + 1 / 30, ("student", "q2", 2)),  # exactly t_2 of q2
        (0.30, ("student", "q2", 3)),
        (0.34, ("student", "q2", 4)),
        (0.386, ("student", "q2", 5)),  # t_5 = 0.3533 .. expiry 0.38667
        (0.3867, ("reference", None, None)),  # every result expired: the reference alone
    ]
    rows, _, _ = run_timeline(ex, events + [(t, "cmd", want) for t, want in table])
    for t, got, want in rows:
        assert got == want, f"t={t}: executed {got}, expected {want}"


def test_a_valid_step_is_held_until_its_next_timestamp_then_the_next_step_runs():
    ex = executor()
    ex.submit_reference(reference(0.0), 0.0)
    q = ex.start_student_query(0.1)
    d_force = torch.zeros(K, 9, dtype=torch.float64)
    d_force[:, 0] = 0.001 * torch.arange(1, K + 1, dtype=torch.float64)  # step j pushes x by j mm
    assert ex.complete_student_query(q.id, (d_force, torch.zeros_like(d_force)), 0.1)
    # 100 Hz control ticks covering all 5 steps (0.1 .. 0.26)
    ticks = 0.1 + np.arange(0, 17) / 100.0
    held = {}
    for t in ticks:
        cmd = ex.command(t)
        j = int(math.floor((t - 0.1) * F_A + 1e-9)) + 1
        assert (cmd.query_id, cmd.step) == (q.id, j)
        t_j = 0.1 + (j - 1) / F_A
        assert cmd.reference_time == pytest.approx(t_j)
        # the reference at t_j (not at t) plus the step's correction: x = 0.01 * (t_j * 30) + j mm
        assert float(cmd.pos[0, 0]) == pytest.approx(0.01 * t_j * F_A + 0.001 * j, abs=1e-12)
        if j in held:
            assert torch.equal(held[j], cmd.pos)  # held: bitwise the same command within a step
        held[j] = cmd.pos
    assert sorted(held) == [1, 2, 3, 4, 5]


def test_steps_before_a_late_result_are_skipped_and_a_result_ready_after_expiry_is_never_used():
    ex = executor()
    ex.submit_reference(reference(0.0), 0.0)
    late = ex.start_student_query(0.2)
    ex.complete_student_query(late.id, corrections(0.1), 0.27)  # ready during step 3
    too_late = ex.start_student_query(0.21)
    # ready after its expiry
    ex.complete_student_query(too_late.id, corrections(0.2), 0.21 + K / F_A + 0.01)
    assert ex.command(0.269).source == "reference"
    first = ex.command(0.27)
    assert (first.query_id, first.step) == (
        late.id,
        3,
    )  # steps 1 and 2 expired while it was computed
    for t in np.arange(0.27, 0.45, 0.01):
        cmd = ex.command(t)
        assert cmd.query_id != too_late.id
        if t >= 0.2 + K / F_A:
            assert cmd.source == "reference"
            pos, _, _ = expected_reference_command(reference(0.0), t, make_normalizer())
            torch.testing.assert_close(cmd.pos, pos)
    assert too_late.id not in [q.id for q in ex.queries()]  # dropped once expired
    assert ex.complete_student_query(ex.start_student_query(0.5).id, corrections(), 0.5)


def test_a_query_stays_paired_with_its_reference_across_a_reference_update():
    norm = make_normalizer()
    ex = executor(normalizer=norm)
    r0 = reference(0.0, pos=(0.3, 0.0, 0.4), rotvec=(0.0, 0.0, 0.0))
    r1 = reference(0.2, pos=(0.35, 0.05, 0.38), rotvec=(0.0, 0.0, 0.3))
    id0 = ex.submit_reference(r0, 0.19)
    qa = ex.start_student_query(0.38)  # R1 not ready yet: paired with R0
    id1 = ex.submit_reference(r1, 0.39)
    assert qa.reference.id == id0
    step_times = torch.from_numpy(0.38 + np.arange(K) / F_A)
    want_ref = interpolate_chunk(r0.chunk, 0.0, step_times, F_A)[:, pose_indices(1)].float()
    # the student sees R0 at t_1..t_K
    torch.testing.assert_close(qa.inputs["reference"], want_ref[None])
    torch.testing.assert_close(
        qa.inputs["timing"],
        torch.from_numpy(np.asarray(timing_features(0.38, 0.0, F_A))).float()[None],
    )
    ex.complete_student_query(qa.id, corrections(0.02), 0.395)

    cmd = ex.command(0.395)  # R1 is ready, but qa's result is valid and keeps its pairing
    assert (cmd.source, cmd.query_id, cmd.reference_id, cmd.step) == ("student", qa.id, id0, 1)
    x0 = 0.01 * 0.38 * F_A  # R0 at t_1 = 0.38 (+1 cm per 1/30 s), relative to S_k0
    torch.testing.assert_close(
        cmd.pos[0], torch.tensor([0.3 + x0 + 0.02, 0.02, 0.42], dtype=torch.float64)
    )
    # converted with S_k0's rotation, not S_k1's
    torch.testing.assert_close(cmd.rot[0], r0.state_rot[0])

    qb = ex.start_student_query(0.40)  # started after R1 became ready: adopts it
    assert qb.reference.id == id1
    ex.complete_student_query(qb.id, corrections(0.0), 0.405)
    assert ex.command(0.404).query_id == qa.id
    cmd = ex.command(0.405)
    assert (cmd.query_id, cmd.reference_id) == (qb.id, id1)
    x1 = 0.01 * (0.40 - 0.2) * F_A
    torch.testing.assert_close(
        cmd.pos[0], torch.tensor([0.35 + x1, 0.05, 0.38], dtype=torch.float64)
    )
    torch.testing.assert_close(cmd.rot[0], r1.state_rot[0])


def test_a_newer_reference_is_not_used_before_its_ready_time_and_a_stale_one_never():
    norm = make_normalizer()
    ex = executor(normalizer=norm)
    r0, r1 = reference(0.0, pos=(0.1, 0, 0)), reference(0.2, pos=(0.2, 0, 0))
    ex.submit_reference(r0, 0.19)
    ex.submit_reference(r1, 0.39)  # submitted at once, usable only from 0.39
    assert ex.command(0.389).reference_id == 0
    assert ex.start_student_query(0.389).reference.id == 0
    cmd = ex.command(0.39)
    assert (cmd.source, cmd.reference_id) == ("reference", 1)
    torch.testing.assert_close(cmd.pos, expected_reference_command(r1, 0.39, norm)[0])

    # overlapping queries: a reference that started earlier but finishes later is
    # stale and never executed
    ex.reset()
    ex.submit_reference(reference(0.0, pos=(0.1, 0, 0)), 0.5)
    ex.submit_reference(reference(0.1, pos=(0.2, 0, 0)), 0.3)
    assert ex.command(0.29) is None
    assert [ex.command(t).reference_id for t in (0.3, 0.45, 0.5, 0.7)] == [1, 1, 1, 1]


def test_clock_and_input_errors_are_loud():
    ex = executor()
    ex.submit_reference(reference(0.0), 0.1)
    ex.command(0.2)
    with pytest.raises(ValueError, match="clock went back"):
        ex.command(0.1)
    with pytest.raises(ValueError, match="before the current time"):
        ex.submit_reference(reference(0.15), 0.18)
    with pytest.raises(ValueError, match="order their queries started"):
        ex.submit_reference(reference(-0.1), 0.3)
    with pytest.raises(ValueError, match="needs its pooled prefix"):
        ex.submit_reference(Reference(x_chunk(), torch.zeros(1, 3), torch.eye(3)[None], 0.2), 0.3)
    q = ex.start_student_query(0.2)
    with pytest.raises(KeyError):
        ex.complete_student_query(q.id + 1, corrections(), 0.3)
    with pytest.raises(ValueError, match="must be"):
        ex.complete_student_query(q.id, (torch.zeros(K, 10), torch.zeros(K, 9)), 0.3)
    with pytest.raises(ValueError, match="NaN"):
        ex.complete_student_query(q.id, (torch.full((K, 9), math.nan), torch.zeros(K, 9)), 0.3)
    # batch 1 accepted
    assert ex.complete_student_query(q.id, (torch.zeros(1, K, 9), torch.zeros(1, K, 9)), 0.3)
    with pytest.raises(ValueError, match="already completed"):
        ex.complete_student_query(q.id, corrections(), 0.3)
    bad = reference(0.3)
    bad.chunk[2, 0] = math.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        ex.submit_reference(bad, 0.4)


# --- clipping -------------------------------------------------------------------------------------


def x_corrections(f_mm: float, d_mm: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(K, 9) dF_hat, dD_hat moving x by f_mm / d_mm (identity normalizer:
    normalized = raw, metres)."""
    d_force, d_delay = (
        torch.zeros(K, 9, dtype=torch.float64),
        torch.zeros(K, 9, dtype=torch.float64),
    )
    d_force[:, 0], d_delay[:, 0] = f_mm / 1000.0, d_mm / 1000.0
    return d_force, d_delay


def test_each_correction_is_clipped_separately_then_the_total():
    ex = executor(clip_translation_mm=10.0, clip_total_translation_mm=15.0)
    ex.submit_reference(reference(0.0), 0.0)
    base = float(ex.command(0.0).pos[0, 0])
    for (f, d), want in {
        (50.0, -5.0): 5.0,
        (50.0, -50.0): 0.0,
        (3.0, 4.0): 7.0,
        (50.0, 50.0): 15.0,
        (-50.0, 8.0): -2.0,
    }.items():
        ex.reset()
        ex.submit_reference(reference(0.0), 0.0)
        q = ex.start_student_query(0.0)
        ex.complete_student_query(q.id, x_corrections(f, d), 0.0)
        cmd = ex.command(0.0)
        # a clip of the sum alone would give 0 for (50, -50) and 15 for (50, -5), not 0 and 5
        assert 1000.0 * (float(cmd.pos[0, 0]) - base) == pytest.approx(want, abs=1e-9), (f, d)


def test_commands_of_many_executors_are_each_executors_own_commands_bit_for_bit():
    norm = floor_normalizer(2)
    g = torch.Generator().manual_seed(6)

    def replica(i):
        ex = Executor(ExecutorConfig(k_steps=K, image_hz=F_A, clip_translation_mm=8.0), norm, 2)
        if i % 4:  # one in four has no reference yet: its command is None
            chunk = (
                torch.randn(H, 20, generator=torch.Generator().manual_seed(i), dtype=torch.float64)
                * 0.1
            )
            ex.submit_reference(
                reference(
                    0.0, pos=(0.1 * i, 0.0, 0.2), rotvec=(0.0, 0.1 * i, 0.0), chunk=chunk, n_arms=2
                ),
                0.0,
            )
        return ex

    together, alone = [replica(i) for i in range(8)], [replica(i) for i in range(8)]
    for tick in range(12):
        t = tick / 100
        if (
            tick % 3 == 0
        ):  # a student result every third tick; the commands between hold or re-step it
            result = [torch.randn(K, 18, generator=g, dtype=torch.float64) * 0.3 for _ in range(2)]
            for ex in together[1::2] + alone[1::2]:
                q = ex.start_student_query(t)
                if q is not None:
                    ex.complete_student_query(q.id, result, t)
        got = commands(together, [t] * len(together))
        for cmd, ex in zip(got, alone, strict=True):
            want = ex.command(t)
            assert (cmd is None) == (want is None)
            if want is not None:
                assert (cmd.source, cmd.query_id, cmd.step) == (
                    want.source,
                    want.query_id,
                    want.step,
                )
                assert (
                    cmd.pos.equal(want.pos)
                    and cmd.rot.equal(want.rot)
                    and cmd.gripper.equal(want.gripper)
                )
    assert {c.source for c in got if c is not None} == {"student", "reference"}
    with pytest.raises(ValueError, match="one arm count"):
        commands([executor(1), executor(2)], [0.0, 0.0])


def floor_normalizer(n_arms: int) -> Normalizer:
    """Translation std 5 cm, rotation channels at the normalizer's floor (1e-3), as for a
    task without turning."""
    per_arm = [0.05] * 3 + [1e-3] * 6 + [0.2]
    mean = [0.01, -0.02, 0.03] + EYE6 + [0.5]
    return make_normalizer(
        n_arms, mean=torch.tensor(mean * n_arms), std=torch.tensor(per_arm * n_arms)
    )


def floor_clip(n_arms: int) -> tuple[CorrectionClip, torch.Tensor, torch.Tensor]:
    """The clip of floor_normalizer(n_arms) and its pose channels' mean and std (9A,)."""
    norm, pose = floor_normalizer(n_arms), pose_indices(n_arms)
    mean, std = norm.action_mean.double()[pose], norm.action_std.double()[pose]
    return CorrectionClip(mean, std, n_arms), mean, std


def test_the_clip_screen_is_the_tensor_angle_and_never_changes_a_clip():
    from fdl.deploy.executor import _turn_deg, _turn_deg_bound

    clip, mean, std = floor_clip(1)
    g = torch.Generator().manual_seed(1)
    for i in range(300):
        raw_r = torch.cat(
            [
                torch.zeros(3, dtype=torch.float64),
                torch.from_numpy(Rotation.random(random_state=i).as_matrix()[:, :2].T.reshape(6)),
            ]
        )
        r = (raw_r - mean) / std
        c = torch.randn(9, generator=g, dtype=torch.float64) * 10 ** (
            -4 + 4 * torch.rand(1, generator=g).item()
        )
        _, deg = clip.magnitude(c, r)
        r6, c6 = raw_r[3:].tolist(), (c * std)[3:].tolist()
        assert _turn_deg(r6, c6) == pytest.approx(float(deg), abs=1e-11) and _turn_deg_bound(
            r6, c6
        ) >= float(deg)
        unturned = clip(c, r, 30.0, math.inf)  # the translation bound alone
        for bound in (
            2.0 * float(deg),
            float(deg),
        ):  # within the bound, and exactly on it: not turned back
            assert clip(c, r, 30.0, bound).equal(unturned)
        turned = clip(c, r, 30.0, 0.5 * float(deg))
        assert float(clip.magnitude(turned, r)[1]) == pytest.approx(0.5 * float(deg))


def _tensor_clip(clip: CorrectionClip, c, r, translation_mm: float, rotation_deg: float):
    """The clip without the float screens: both magnitudes on tensors, then both bounds applied."""
    raw_c, raw_r = clip._raw(c, r)
    mm, deg = clip.magnitude(c, r)
    out = raw_c.clone()
    out[:, :3] *= (translation_mm / mm.clamp_min(1e-12)).clamp_max(1.0)[:, None]
    clip.turn_back(out, raw_c, raw_r, deg, rotation_deg)
    return out.flatten() / clip.std


def test_the_clip_screens_change_no_bit_whichever_bound_acts():
    clip, mean, std = floor_clip(2)
    g = torch.Generator().manual_seed(2)
    acted = set()
    for i in range(400):
        raw_r = torch.cat(
            [
                torch.cat(
                    [
                        torch.randn(3, generator=g, dtype=torch.float64) * 0.1,
                        torch.from_numpy(
                            Rotation.random(random_state=2 * i + a).as_matrix()[:, :2].T.reshape(6)
                        ),
                    ]
                )
                for a in range(2)
            ]
        )
        r = (raw_r - mean) / std
        scale = torch.tensor(
            [10 ** (-3 + 3 * torch.rand(1, generator=g).item()) for _ in range(2)],
            dtype=torch.float64,
        ).repeat_interleave(9)
        c = torch.randn(18, generator=g, dtype=torch.float64) * scale
        for translation_mm, rotation_deg in (
            (30.0, 2.0),
            (5.0, 2.0),
            (30.0, 0.05),
            (1.0, 0.01),
            (30.0, math.inf),
        ):
            want = _tensor_clip(clip, c, r, translation_mm, rotation_deg)
            assert clip(c, r, translation_mm, rotation_deg).equal(want), (
                i,
                translation_mm,
                rotation_deg,
            )
            mm, deg = clip.magnitude(c, r)
            acted.add((bool((mm > translation_mm).any()), bool((deg > rotation_deg).any())))
    assert acted == {
        (False, False),
        (True, False),
        (False, True),
        (True, True),
    }  # every case was exercised


def test_correction_clip_bounds_translation_and_rotation_per_arm_in_physical_units():
    norm = floor_normalizer(2)
    pose = pose_indices(2)
    clip = CorrectionClip(norm.action_mean.double()[pose], norm.action_std.double()[pose], 2)
    raw_r = torch.tensor(([0.0, 0.0, 0.0] + EYE6) * 2, dtype=torch.float64)
    r = (raw_r - norm.action_mean.double()[pose]) / norm.action_std.double()[pose]
    g = torch.Generator().manual_seed(0)
    c = torch.zeros(18, dtype=torch.float64)
    # arm 1: huge translation and rotation
    c[:9] = torch.randn(9, generator=g, dtype=torch.float64) * 1e3
    c[9:12] = 0.01  # arm 2: 0.5 mm in each axis, no rotation: untouched
    mm, deg = clip.magnitude(c, r)
    assert mm[0] > 1e3 and deg[0] > 45.0 and deg[1] == 0.0
    out = clip(c, r, 20.0, 5.0)
    mm_out, deg_out = clip.magnitude(out, r)
    assert float(mm_out[0]) == pytest.approx(20.0) and float(deg_out[0]) == pytest.approx(5.0)
    torch.testing.assert_close(out[9:], c[9:], rtol=0, atol=0)
    # the clipped rotation lies on the geodesic to the unclipped one
    raw = lambda x: (x * norm.action_std.double()[pose] + norm.action_mean.double()[pose])[3:9]  # noqa: E731
    r0, r1, r2 = (six_d_to_matrix(raw(x)) for x in (r, r + c, r + out))
    total, part = float(rotation_angle(r0, r1)), float(rotation_angle(r2, r1))
    assert math.degrees(total) - math.degrees(part) == pytest.approx(5.0)
    assert clip(c, r, math.inf, math.inf).equal(c)


# --- execution variants ---------------------------------------------------------------------------


def variant_setup(variant: str, **overrides):
    mean = torch.tensor([0.01, -0.02, 0.03] + [0.0] * 6 + [0.1], dtype=torch.float32)
    std = torch.tensor([0.05, 0.04, 0.03] + [0.5] * 6 + [0.2], dtype=torch.float32)
    norm = make_normalizer(mean=mean, std=std)
    ex = Executor(
        ExecutorConfig(**METHODS[variant].executor, k_steps=K, image_hz=F_A, **overrides), norm, 1
    )
    ref = reference(0.0, pos=(0.4, 0.1, 0.3), rotvec=(0.1, -0.2, 0.3))
    ex.submit_reference(ref, 0.19)
    return ex, ref, norm, std.double()


@pytest.mark.parametrize(
    "variant, force, delay",
    [
        ("full", True, True),
        ("no_force_correction", False, True),
        ("no_delay_correction", True, False),
        ("zeroed_correction_input", True, True),
        ("shuffled_correction_input", True, True),
        ("single_head", True, True),
    ],
)
def test_correction_variants_compose_the_enabled_corrections(variant, force, delay):
    ex, ref, norm, std = variant_setup(variant)
    q = ex.start_student_query(0.2)
    ex.complete_student_query(q.id, corrections(0.04, 0.01), 0.2)  # a few mm: within every bound
    cmd = ex.command(0.2)
    # t_1 = 0.2: A_ref(t_1)
    want_pos, want_rot, want_grip = expected_reference_command(ref, 0.2, norm)
    shift = (0.04 if force else 0.0) + (0.01 if delay else 0.0)
    # normalized units times the std
    torch.testing.assert_close(cmd.pos, want_pos + shift * std[:3])
    torch.testing.assert_close(cmd.rot, want_rot)
    # the gripper always comes from the reference
    torch.testing.assert_close(cmd.gripper, want_grip)


@pytest.mark.parametrize(
    "variant", ["reference_only", "temporal_teacher", "forcevla", "no_force_vla"]
)
def test_reference_only_and_direct_chunks_execute_the_interpolated_chunk_at_t(variant):
    ex, ref, norm, _ = variant_setup(variant)
    assert not ex.uses_student
    with pytest.raises(RuntimeError, match="runs no student"):
        ex.start_student_query(0.2)
    for t in (
        0.19,
        0.2,
        0.2137,
        0.5,
        10.0,
    ):  # between chunk steps, and held at the last step past the end
        cmd = ex.command(t)
        want = expected_reference_command(ref, t, norm)
        assert cmd.source == "reference" and cmd.reference_time == t
        for got, exp in zip((cmd.pos, cmd.rot, cmd.gripper), want, strict=True):
            torch.testing.assert_close(got, exp, rtol=0, atol=1e-12)


def test_full_action_executes_the_predicted_pose_within_the_total_bound():
    ex, ref, norm, std = variant_setup(
        "full_action", clip_translation_mm=1.0, clip_total_translation_mm=30.0
    )
    q = ex.start_student_query(0.2)
    ref_pose = interpolate_chunk(ref.chunk, 0.0, torch.from_numpy(0.2 + np.arange(K) / F_A), F_A)[
        :, pose_indices(1)
    ]
    full = ref_pose.clone()
    full[:, 0] += 0.25  # 12.5 mm
    full[:, 1] += (
        1.0  # 40 mm: 41.9 mm in all, scaled to the total bound (the per-part bound does not apply)
    )
    ex.complete_student_query(q.id, (full, torch.zeros_like(full)), 0.2)
    cmd = ex.command(0.2)
    want_pos, want_rot, _ = expected_reference_command(ref, 0.2, norm)
    shift = torch.tensor([0.25, 1.0, 0.0], dtype=torch.float64) * std[:3]
    torch.testing.assert_close(cmd.pos[0], want_pos[0] + shift * 0.030 / shift.norm())
    torch.testing.assert_close(cmd.rot, want_rot)


CORRECTING = [v for v in METHODS if ExecutorConfig(**METHODS[v].executor).uses_student]


@pytest.mark.parametrize("variant", CORRECTING)
def test_huge_corrections_respect_the_physical_bounds_per_arm_for_every_variant(variant):
    n_arms = 2
    norm = floor_normalizer(n_arms)
    bounds = {
        "clip_translation_mm": 20.0,
        "clip_rotation_deg": 5.0,
        "clip_total_translation_mm": 30.0,
        "clip_total_rotation_deg": 8.0,
    }
    ex = Executor(
        ExecutorConfig(**METHODS[variant].executor, k_steps=K, image_hz=F_A, **bounds), norm, n_arms
    )
    chunk = x_chunk(n_arms)
    chunk = (
        chunk - norm.action_mean.double()
    ) / norm.action_std.double()  # the raw x_chunk, normalized
    ref = reference(0.0, pos=(0.4, 0.1, 0.3), rotvec=(0.1, -0.2, 0.3), chunk=chunk, n_arms=n_arms)
    ex.submit_reference(ref, 0.0)
    q = ex.start_student_query(0.0)
    g = torch.Generator().manual_seed(3)
    huge = torch.randn(K, 9 * n_arms, generator=g, dtype=torch.float64) * 1e3
    ex.complete_student_query(q.id, (huge, huge.clone()), 0.0)
    alone_pos, alone_rot, _ = expected_reference_command(ref, 0.0, norm, n_arms)
    cmd = ex.command(0.0)
    mm = 1000.0 * (cmd.pos - alone_pos).norm(dim=-1)
    deg = torch.rad2deg(rotation_angle(alone_rot, cmd.rot))
    cfg = ex.config
    both = cfg.prediction != "corrections" or (
        cfg.use_force_correction and cfg.use_delay_correction
    )
    # both parts (or one predicted total) reach the total bound; a single part
    # stops at its own bound
    want_mm, want_deg = (30.0, 8.0) if both else (20.0, 5.0)
    torch.testing.assert_close(
        mm, torch.full((n_arms,), want_mm, dtype=torch.float64), rtol=0, atol=1e-6
    )
    torch.testing.assert_close(
        deg, torch.full((n_arms,), want_deg, dtype=torch.float64), rtol=0, atol=1e-6
    )


def test_no_variant_sets_its_own_bounds():
    assert not any(k in m.executor for m in METHODS.values() for k in CLIP_KEYS)
    bounds = dict(zip(CLIP_KEYS, (11.0, 2.0, 13.0, 3.0), strict=True))
    for variant in METHODS:
        cfg = ExecutorConfig(**METHODS[variant].executor, **bounds)
        assert {k: getattr(cfg, k) for k in CLIP_KEYS} == bounds, variant


def test_variant_table_and_config_validation():
    assert set(METHODS) >= {
        "full",
        "reference_only",
        "no_force_correction",
        "no_delay_correction",
        "zeroed_correction_input",
        "shuffled_correction_input",
        "full_action",
        "temporal_teacher",
        "forcevla",
        "no_force_vla",
    }
    assert ExecutorConfig(**METHODS["reference_only"].executor).uses_student is False
    assert ExecutorConfig(**METHODS["no_delay_correction"].executor).uses_student is True
    assert ExecutorConfig(**METHODS["temporal_teacher"].executor).direct_chunks is True
    with pytest.raises(KeyError, match="unknown method"):
        method("fulll")
    with pytest.raises(KeyError, match="clip_forc"):
        ExecutorConfig.from_mapping({"clip_forc": 1.0})
    with pytest.raises(ValueError, match="direct_chunks"):
        ExecutorConfig(direct_chunks=True)
    with pytest.raises(ValueError, match="full_action"):
        ExecutorConfig(prediction="full_action", use_delay_correction=False)
    with pytest.raises(ValueError, match="combined"):
        ExecutorConfig(prediction="combined", use_force_correction=False)
    with pytest.raises(ValueError, match="clip_total_rotation_deg"):
        ExecutorConfig(clip_total_rotation_deg=0.0)
    cfg = ExecutorConfig.from_mapping({"clip_translation_mm": 2, "use_force_correction": False})
    assert cfg.clip_translation_mm == 2.0 and not cfg.use_force_correction
    with pytest.raises(RuntimeError, match="fitted"):
        Executor(ExecutorConfig(), Normalizer(10, 10, 6), 1)


# --- a perfect student reproduces the force-conditioned teacher -----------------------------------


def perfect_student_case(n_arms, rot_k, rot_t, cond_rotation: bool, seed=0):
    g = torch.Generator().manual_seed(seed)
    d, a = PER_ARM * n_arms, n_arms
    mean = (torch.randn(d, generator=g) * 0.02).float()
    std = (0.02 + torch.rand(d, generator=g) * 0.1).float()
    mean[[i * PER_ARM + 9 for i in range(a)]], std[[i * PER_ARM + 9 for i in range(a)]] = 0.5, 0.3
    norm = make_normalizer(n_arms, mean, std)
    pose_index = torch.tensor(pose_indices(a))

    def relative_chunk(n):  # smooth raw chunks relative to a state, then normalized
        per_arm = torch.zeros(n, a, PER_ARM, dtype=torch.float64)
        steps = torch.arange(n, dtype=torch.float64)[:, None, None]
        per_arm[..., :3] = (
            0.004 * steps * torch.randn(1, a, 3, generator=g, dtype=torch.float64) + 0.01
        )
        rel = rotation([0.02, -0.01, 0.03])
        per_arm[..., 3:9] = torch.cat([rel[:, 0], rel[:, 1]]) + 0.01 * steps / n
        per_arm[..., 9] = 0.4
        return (per_arm.flatten(-2) - mean.double()) / std.double()

    pos_k = torch.randn(a, 3, generator=g, dtype=torch.float64) * 0.1 + 0.4
    pos_t = pos_k + torch.tensor([0.012, -0.007, 0.004], dtype=torch.float64)
    rot_k, rot_t = rot_k[None].expand(a, 3, 3).clone(), rot_t[None].expand(a, 3, 3).clone()
    t_k, r_k, t = 0.0, 0.19, 0.23  # t lies between chunk steps
    chunk = relative_chunk(H)
    ref = relative_chunk(K) + 0.05  # ref_{t|k} (K, 10A), normalized, relative to S_t
    cond = ref.clone()
    delta = torch.zeros(K, a, PER_ARM, dtype=torch.float64)
    delta[..., :3] = torch.randn(K, a, 3, generator=g, dtype=torch.float64) * 0.5
    if cond_rotation:
        delta[..., 3:9] = torch.randn(K, a, 6, generator=g, dtype=torch.float64) * 0.05
    cond += delta.flatten(-2)

    step_times = torch.from_numpy(t + np.arange(K) / F_A)
    ref_interp = interpolate_chunk(chunk, t_k, step_times, F_A)
    gamma = alignment(
        ref[None], norm, a, pose_index, (pos_t[None], rot_t[None]), (pos_k[None], rot_k[None])
    )
    d_force = force_target(cond[None], ref[None], pose_index)[0]
    d_delay = delay_target(ref[None], ref_interp[None], gamma, pose_index)[0]

    ex = Executor(
        ExecutorConfig(k_steps=K, image_hz=F_A, **dict.fromkeys(CLIP_KEYS, math.inf)), norm, a
    )
    ex.submit_reference(Reference(chunk, pos_k, rot_k, t_k, context()), r_k)
    q = ex.start_student_query(t)
    torch.testing.assert_close(q.inputs["reference"][0], ref_interp[:, pose_index].float())
    ex.complete_student_query(q.id, (d_force, d_delay), t + 0.002)
    cmds = [
        ex.command(float(t_j) + 0.004) for t_j in step_times
    ]  # inside each step, on the 100 Hz-ish ticks
    assert [c.step for c in cmds] == list(range(1, K + 1))
    return norm, (pos_t, rot_t), (pos_k, rot_k), cond, gamma, ref_interp, cmds


@pytest.mark.parametrize("n_arms", [1, 2])
@pytest.mark.parametrize(
    "case", ["rotated_states_translation_force", "same_rotation_rotational_force"]
)
def test_a_perfect_student_reproduces_the_conditioned_teacher_at_s_k(n_arms, case):
    r_t = rotation([0.05, -0.1, 0.2])
    r_k = rotation([0.0, 0.1, -0.15]) if case == "rotated_states_translation_force" else r_t
    norm, (pos_t, rot_t), _, cond, _, ref_interp, commands = perfect_student_case(
        n_arms, r_k, r_t, cond_rotation=case == "same_rotation_rotational_force"
    )
    raw_cond = cond * norm.action_std.double() + norm.action_mean.double()
    # cond_j made absolute from S_t
    want_pos, want_rot, _ = to_absolute(pos_t, rot_t, raw_cond, n_arms)
    grip = (ref_interp * norm.action_std.double() + norm.action_mean.double())[
        :, [i * PER_ARM + 9 for i in range(n_arms)]
    ]
    for j, cmd in enumerate(commands):
        torch.testing.assert_close(cmd.pos, want_pos[j], rtol=0, atol=1e-5)
        torch.testing.assert_close(cmd.rot, want_rot[j], rtol=0, atol=1e-5)
        # gripper from A_ref(t_j)
        torch.testing.assert_close(cmd.gripper, grip[j], rtol=0, atol=1e-9)


def test_a_perfect_student_executes_p_cond_plus_gamma_in_general():
    """With rotated states AND a rotational force correction the executor still composes
    P(cond) + Gamma exactly.

    (Gamma is computed from ref, so P(cond) + Gamma equals cond re-expressed at S_k only up to the
    rotation of the force correction's 6D part by R_k^T R_t - I; the translation
    part is always exact.)
    """
    n_arms = 1
    norm, (pos_t, rot_t), (pos_k, rot_k), cond, gamma, ref_interp, commands = perfect_student_case(
        n_arms, rotation([0.0, 0.1, -0.15]), rotation([0.05, -0.1, 0.2]), cond_rotation=True, seed=1
    )
    vec = ref_interp.clone()
    pose_index = pose_indices(n_arms)
    vec[:, pose_index] = cond[:, pose_index] + gamma[0]
    want_pos, want_rot, _ = to_absolute(
        pos_k, rot_k, vec * norm.action_std.double() + norm.action_mean.double(), 1
    )
    exact_pos, _, _ = to_absolute(
        pos_t, rot_t, cond * norm.action_std.double() + norm.action_mean.double(), 1
    )
    for j, cmd in enumerate(commands):
        torch.testing.assert_close(cmd.pos, want_pos[j], rtol=0, atol=1e-9)
        torch.testing.assert_close(cmd.rot, want_rot[j], rtol=0, atol=1e-9)
        # translation: exact anyway
        torch.testing.assert_close(cmd.pos, exact_pos[j], rtol=0, atol=1e-9)


# --- stale references: queries older than the student's trained cache ages ------------------------

TRAINED_MAX = 0.3  # s: the student saw ages up to 0.3 s
R0_POS, R1_POS = (0.3, 0.0, 0.4), (0.35, 0.05, 0.38)


def stale_timeline(rule: str, trained_max: float = TRAINED_MAX):
    """The loop's pattern on a hand-built timeline: R0 (t_k = 0, ready 0.19), R1 (t_k = 0.4, ready
    0.6); a student query on every 10 ms tick from 0.19 (ready 2.4 ms later, +2 cm in x), a command
    on every tick up to 0.7 s. Returns the executor, {tick: command}, {start time: query}."""
    ex = executor(stale_reference=rule, trained_max_age_s=trained_max)
    ex.submit_reference(reference(0.0, pos=R0_POS), 0.19)
    commands, queries = {}, {}
    for i in range(19, 71):
        t = i / 100
        if i == 40:
            ex.submit_reference(reference(0.4, pos=R1_POS), 0.6)
        q = ex.start_student_query(t)
        queries[round(t, 2)] = q
        assert ex.complete_student_query(q.id, corrections(0.02), t + 0.0024)
        commands[round(t, 2)] = ex.command(t)
    return ex, commands, queries


def _beyond(t_s: float) -> bool:
    """Whether the query started at t_s (paired with R0 before 0.6, R1 from 0.6) is older
    than TRAINED_MAX."""
    return t_s - (0.0 if t_s < 0.6 - 1e-9 else 0.4) > TRAINED_MAX + 1e-9


@pytest.mark.parametrize("rule", ["extrapolate", "clamp", "reference_alone", "hold"])
def test_every_rule_flags_the_queries_beyond_the_trained_ages_alike(rule):
    _, commands, queries = stale_timeline(rule)
    for t_s, q in queries.items():
        assert q.cache_age_s == pytest.approx(t_s - (0.0 if t_s < 0.6 - 1e-9 else 0.4))
        assert q.beyond_range == _beyond(t_s), t_s
    for t, cmd in commands.items():
        # the query of the previous tick commands (ready 2.4 ms after its start)
        active = round(t - 0.01, 2)
        if t == 0.19:
            assert cmd.source == "reference" and cmd.cache_age_s is None and not cmd.beyond_range
            continue
        assert cmd.cache_age_s == pytest.approx(queries[active].cache_age_s)
        assert cmd.beyond_range == _beyond(active), t


def test_extrapolate_is_todays_behaviour_and_the_default():
    assert ExecutorConfig().stale_reference == "extrapolate" and math.isinf(
        ExecutorConfig().trained_max_age_s
    )
    _, bounded, queries = stale_timeline("extrapolate")
    _, unbounded, plain = stale_timeline("extrapolate", trained_max=math.inf)
    for t in bounded:
        a, b = bounded[t], unbounded[t]
        assert (a.source, a.query_id, a.step) == (b.source, b.query_id, b.step)
        assert torch.equal(a.pos, b.pos) and torch.equal(a.rot, b.rot)
        assert not b.beyond_range  # no trained range known: nothing is beyond it
        assert a.source == ("reference" if t == 0.19 else "student")
    for t_s in queries:  # the student is given its true (extrapolated) age
        assert torch.equal(queries[t_s].inputs["timing"], plain[t_s].inputs["timing"])
        assert float(queries[t_s].inputs["timing"][0, 0]) == pytest.approx(
            queries[t_s].cache_age_s, abs=1e-6
        )


def test_clamp_feeds_the_trained_max_age_with_the_true_phase_and_executes_the_correction():
    _, commands, queries = stale_timeline("clamp")
    _, extrapolated, _ = stale_timeline("extrapolate")
    for t_s, q in queries.items():
        age, phase = (float(x) for x in q.inputs["timing"][0])
        true = timing_features(np.float64(t_s), np.float64(t_s - q.cache_age_s), F_A)
        assert age == pytest.approx(TRAINED_MAX if q.beyond_range else q.cache_age_s, abs=1e-6)
        # where t_j falls between chunk steps
        assert phase == pytest.approx(float(true[1]), abs=1e-6)
    for t, cmd in commands.items():  # a perfect-in-range student: the same commands as extrapolate
        assert cmd.source == extrapolated[t].source and torch.equal(cmd.pos, extrapolated[t].pos)


def test_reference_alone_executes_the_latest_reference_alone_for_beyond_range_results():
    norm = make_normalizer()
    _, commands, _ = stale_timeline("reference_alone")
    for t, cmd in commands.items():
        if cmd.beyond_range:
            assert cmd.source == "reference" and cmd.query_id is None and cmd.composition is None
            # R1 ready at 0.6
            latest = reference(0.0, pos=R0_POS) if t < 0.6 else reference(0.4, pos=R1_POS)
            pos, rot, _ = expected_reference_command(latest, t, norm)
            torch.testing.assert_close(cmd.pos, pos)
            torch.testing.assert_close(cmd.rot, rot)
        elif t > 0.19:
            assert cmd.source == "student"
    assert [t for t, c in commands.items() if c.beyond_range] == [
        round(0.32 + i / 100, 2) for i in range(29)
    ]
    # R1 brings the ages back
    assert commands[0.61].source == "student" and commands[0.61].reference_id == 1


def test_hold_repeats_the_last_command_while_the_active_result_is_beyond_range():
    _, commands, _ = stale_timeline("hold")
    last_in_range = commands[
        0.31
    ]  # the query of 0.30 s: age 0.30 = the trained max, still in range
    assert last_in_range.source == "student" and not last_in_range.beyond_range
    for t in [round(0.32 + i / 100, 2) for i in range(29)]:  # 0.32 .. 0.60
        cmd = commands[t]
        assert cmd.source == "held" and cmd.beyond_range
        assert torch.equal(cmd.pos, last_in_range.pos) and torch.equal(cmd.rot, last_in_range.rot)
        assert torch.equal(cmd.gripper, last_in_range.gripper)
    assert commands[0.61].source == "student" and not commands[0.61].beyond_range


def test_hold_without_a_previous_command_executes_the_reference_alone():
    ex = executor(stale_reference="hold", trained_max_age_s=0.1)
    ex.submit_reference(reference(0.0), 0.19)
    q = ex.start_student_query(0.19)  # age 0.19 > 0.1 from the start
    ex.complete_student_query(q.id, corrections(0.02), 0.19)
    first = ex.command(0.19)
    assert first.source == "reference" and first.beyond_range
    second = ex.command(0.2)
    assert second.source == "held" and torch.equal(second.pos, first.pos)


def test_stale_reference_settings_are_validated_and_read_from_the_deploy_section():
    with pytest.raises(ValueError, match="stale_reference"):
        ExecutorConfig(stale_reference="freeze")
    with pytest.raises(ValueError, match="trained_max_age_s"):
        ExecutorConfig(trained_max_age_s=0.0)
    from fdl.config import compose

    cfg = compose(["smoke"], ["deploy.stale_reference=clamp"])
    assert ExecutorConfig.from_run_config(cfg).stale_reference == "clamp"
    assert ExecutorConfig.from_run_config(compose(["smoke"])).stale_reference == "extrapolate"


# --- the delay correction's age limit -------------------------------------------------------------

LIMIT = {"delay_max_age_s": 0.4, "delay_fade_s": 0.1}


@pytest.mark.parametrize(
    "age, weight", [(0.2, 1.0), (0.3, 1.0), (0.35, 0.5), (0.4, 0.0), (0.5, 0.0)]
)
def test_the_delay_correction_fades_to_zero_at_its_age_limit_and_the_force_correction_stays(
    age, weight
):
    ex, ref, norm, std = variant_setup("full", **LIMIT)
    q = ex.start_student_query(age)  # the reference was observed at t_k = 0
    assert q.cache_age_s == pytest.approx(age)
    ex.complete_student_query(q.id, corrections(0.04, 0.01), age)
    cmd = ex.command(age)
    assert cmd.source == "student"
    force, delay = corrections(0.04, 0.01)
    torch.testing.assert_close(cmd.composition.force, force[0])
    torch.testing.assert_close(cmd.composition.delay, weight * delay[0], rtol=0, atol=1e-12)
    want_pos, _, _ = expected_reference_command(ref, age, norm)
    torch.testing.assert_close(cmd.pos, want_pos + (0.04 + weight * 0.01) * std[:3])


def test_a_zero_fade_cuts_the_delay_correction_just_past_the_limit():
    cut = ExecutorConfig(delay_max_age_s=0.4)
    assert cut.delay_weight(0.4) == 1.0 and cut.delay_weight(0.401) == 0.0
    assert ExecutorConfig(delay_max_age_s=math.inf).delay_weight(100.0) == 1.0  # no limit


def test_a_single_predicted_correction_has_no_delay_part_to_limit():
    ex, ref, norm, std = variant_setup("single_head", **LIMIT)
    q = ex.start_student_query(0.5)
    ex.complete_student_query(q.id, corrections(0.04, 0.01), 0.5)
    want_pos, _, _ = expected_reference_command(ref, 0.5, norm)
    torch.testing.assert_close(ex.command(0.5).pos, want_pos + 0.05 * std[:3])


def test_the_age_limit_is_validated_and_read_from_the_deploy_section():
    with pytest.raises(ValueError, match="delay_max_age_s"):
        ExecutorConfig(delay_max_age_s=0.0)
    with pytest.raises(ValueError, match="delay_fade_s"):
        ExecutorConfig(delay_fade_s=-0.1)
    from fdl.config import compose

    cfg = compose(
        ["smoke"],
        ["deploy.delay_correction_max_age_s=0.45", "deploy.delay_correction_fade_s=0.1"],
    )
    limited = ExecutorConfig.from_run_config(cfg)
    assert (limited.delay_max_age_s, limited.delay_fade_s) == (0.45, 0.1)
    with pytest.raises(ValueError, match="delay_correction_fade_s"):
        compose(["smoke"], ["deploy.delay_correction_fade_s=-1"])
