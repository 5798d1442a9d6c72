"""The latency diagnosis' oracle (fdl.deploy.oracle): with both corrections true, the composed
command is the conditioned teacher's fresh chunk at the current state, re-queried from the
reference's prefix and noise; a single true correction keeps the student's other one; oracles are
labelled and make no record."""

import math

import numpy as np
import pytest
import torch

from fdl.config import compose
from fdl.conventions.layout import to_absolute
from fdl.deploy.executor import ExecutorConfig
from fdl.deploy.oracle import OraclePolicy
from fdl.deploy.policy import Policy, PolicySpec
from fdl.models.language import InstructionTokenizer
from fdl.models.temporal_teacher import TemporalTeacher, random_batch
from fdl.stages.student import StudentModule

pytestmark = pytest.mark.usefixtures("one_torch_thread")
CAMERAS, INSTRUCTION = ("external", "wrist"), "insert the usb plug into the port"
UNCLIPPED = dict(
    clip_translation_mm=math.inf,
    clip_rotation_deg=math.inf,
    clip_total_translation_mm=math.inf,
    clip_total_rotation_deg=math.inf,
)


def parts():
    torch.manual_seed(0)
    cfg = compose(["smoke"], ["data.image_size=16", "model.d_model=16", "model.horizon=12"])
    vocab = InstructionTokenizer.from_instructions([INSTRUCTION]).vocab
    teacher = TemporalTeacher.from_config(cfg, vocab, 1, len(CAMERAS)).eval()
    batch = random_batch(teacher, 8, image_size=16, generator=torch.Generator().manual_seed(1))
    teacher.normalizer.fit(
        batch["state"], batch["actions"].flatten(0, 1), batch["force"].flatten(0, 1)
    )
    with torch.no_grad():  # the agnostic mode differs from the conditioned one, as after stage 2
        teacher.adapter.w_out.weight.normal_(0, 0.1)
    teacher.trained_stage = 2
    student = (
        StudentModule(
            cfg,
            n_arms=1,
            d_prefix=cfg.model.d_model,
            normalizer_state=teacher.normalizer.state_dict(),
        )
        .eval()
        .requires_grad_(False)
    )
    return teacher, student


def observe(t, x, rng):
    return {
        "time": t,
        "tcp_pos": np.array([[x, 0.02, 0.3]]),
        "tcp_rot": np.eye(3)[None],
        "gripper": np.array([0.5]),
        "images": {c: rng.integers(0, 256, (16, 16, 3), dtype=np.uint8) for c in CAMERAS},
    }


def run(policy, rng):
    """A reference queried at t = 0 and a student query at t = 0.25 from another state;
    the command at 0.25."""
    history = policy.history()
    history.append(0.0, rng.normal(size=(1, 6)))
    eps = torch.randn(
        1, policy.horizon, policy.action_dim, generator=torch.Generator().manual_seed(3)
    )
    policy.executor.submit_reference(
        policy.reference(0.0, observe(0.0, 0.40, rng), INSTRUCTION, history, eps), ready_time=0.19
    )
    for tick in range(1, 26):
        history.append(tick / 100, 5.0 * rng.normal(size=(1, 6)))
    now = observe(0.25, 0.43, rng)
    query = policy.executor.start_student_query(0.25)
    result = policy.correct(query, now, history)
    policy.executor.complete_student_query(query.id, result, ready_time=0.25)
    return policy.executor.command(0.25), now, history, eps, query, result


def test_both_true_corrections_command_the_conditioned_teachers_fresh_chunk():
    teacher, student = parts()
    policy = OraclePolicy(
        "full",
        teacher,
        ExecutorConfig(**UNCLIPPED),
        "agnostic",
        CAMERAS,
        16,
        0.1,
        100.0,
        student=student,
        oracle="both",
    )
    command, now, history, eps, query, _ = run(policy, np.random.default_rng(0))
    prefix = query.reference.context
    state = policy.normalizer.normalize_states(
        torch.from_numpy(
            np.concatenate(
                [now["tcp_pos"][0], now["tcp_rot"][0][:, :2].T.reshape(-1), now["gripper"]]
            )
        ).float()[None]
    )
    raw, mask = history.raw(0.25)
    force = policy.normalizer.normalize_wrench_history(
        torch.from_numpy(raw)[None], torch.from_numpy(mask)[None]
    )
    # at S_t
    fresh = teacher.sample(prefix, state, (force, torch.from_numpy(mask)[None]), eps, "conditioned")
    pos, rot, _ = to_absolute(
        torch.from_numpy(now["tcp_pos"]),
        torch.from_numpy(now["tcp_rot"]),
        policy.normalizer.unnormalize_actions(fresh[0, 0].double()),
        1,
    )
    assert command.source == "student"
    torch.testing.assert_close(command.pos, pos, atol=1e-4, rtol=0)
    torch.testing.assert_close(command.rot, rot, atol=1e-4, rtol=0)


def test_one_true_correction_keeps_the_students_other_one():
    teacher, student = parts()
    learned = Policy(
        "full",
        teacher,
        ExecutorConfig(**UNCLIPPED),
        "agnostic",
        CAMERAS,
        16,
        0.1,
        100.0,
        student=student,
    )
    *_, students = run(learned, np.random.default_rng(0))
    for which, kept in (("force", 1), ("delay", 0)):
        oracle = OraclePolicy(
            "full",
            teacher,
            ExecutorConfig(**UNCLIPPED),
            "agnostic",
            CAMERAS,
            16,
            0.1,
            100.0,
            student=student,
            oracle=which,
        )
        *_, result = run(oracle, np.random.default_rng(0))
        assert torch.equal(result[kept], students[kept]) and not torch.equal(
            result[1 - kept], students[1 - kept]
        )


def test_oracles_are_labelled_refused_where_they_do_not_apply_and_never_recorded(tmp_path):
    from fdl.evaluate.records import from_evaluation
    from fdl.evaluate.specs import applied_oracle
    from fdl.methods import METHODS

    spec = PolicySpec(
        "full",
        "t.ckpt",
        "s.ckpt",
        "agnostic",
        ExecutorConfig(),
        CAMERAS,
        16,
        0.1,
        100.0,
        oracle="delay",
    )
    assert (
        spec.label == "full:oracle_delay"
        and PolicySpec(**{**spec.__dict__, "oracle": None}).label == "full"
    )
    cfg = compose(["smoke"], ["deploy.oracle=both"])
    assert {m for m, row in METHODS.items() if applied_oracle(cfg, row)} == {
        "full",
        "no_force_correction",
        "no_delay_correction",
        "zeroed_correction_input",
        "shuffled_correction_input",
        "demo_target",
        "no_schedule_replay",
    }
    teacher, student = parts()
    with pytest.raises(ValueError, match="an oracle replaces the force and delay corrections"):
        OraclePolicy(
            "temporal_teacher",
            teacher,
            ExecutorConfig(
                direct_chunks=True, use_force_correction=False, use_delay_correction=False
            ),
            "conditioned",
            CAMERAS,
            16,
            0.1,
            100.0,
            oracle="both",
        )
    (tmp_path / "trials.json").write_text("{}")
    (tmp_path / "summary.json").write_text("{}")
    (tmp_path / "config.yaml").write_text("deploy: {oracle: delay}\n")
    with pytest.raises(ValueError, match="an oracle is a diagnostic and makes no record"):
        from_evaluation(tmp_path, "latency")


def test_observe_executes_the_students_corrections_and_keeps_the_true_ones_beside_them():
    teacher, student = parts()
    args = ("full", teacher, ExecutorConfig(**UNCLIPPED), "agnostic", CAMERAS, 16, 0.1, 100.0)
    *_, learned = run(Policy(*args, student=student), np.random.default_rng(0))
    *_, true = run(OraclePolicy(*args, student=student, oracle="both"), np.random.default_rng(0))
    observer = OraclePolicy(*args, student=student, oracle="observe")
    *_, query, result = run(observer, np.random.default_rng(0))
    assert all(torch.equal(result[j], learned[j]) for j in range(2))
    (seen,) = observer.observed
    assert seen.cache_age_s == pytest.approx(0.25 - query.reference.query_time)
    for j in range(2):
        assert torch.equal(seen.learned[j], learned[j][0])
        torch.testing.assert_close(seen.true[j], true[j][0], atol=1e-5, rtol=0)
    observer.reset()
    assert observer.observed == []
