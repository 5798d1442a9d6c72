"""A2C2 (configs/baselines/a2c2.yaml: a force-blind correction head on the Temporal Teacher's
chunks, trained on the residual to the demonstration): the head never reads the wrench, in both of
its paths; its reference is the chunk the directly executed teacher runs; its target is the
demonstrated action's residual from that reference."""

import pytest
import torch
from omegaconf import OmegaConf
from test_targets import setup  # noqa: F401 (the fixture: a recorded episode and a fitted teacher)

from fdl.config.schema import StudentConfig
from fdl.data.windows import demonstrated_chunks, states_at
from fdl.methods import METHODS
from fdl.models.correction_student import CorrectionStudent, random_inputs
from fdl.targets.extract import extract_episode

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def blind(n_arms=1) -> CorrectionStudent:
    torch.manual_seed(0)
    return CorrectionStudent(
        StudentConfig(heads="single", force_input=False), n_arms=n_arms, d_prefix=32
    ).eval()


@pytest.mark.parametrize("n_arms", [1, 2])
def test_the_head_never_reads_the_wrench_in_either_path(n_arms):
    student = blind(n_arms)
    x = random_inputs(student, 3, generator=torch.Generator().manual_seed(1))
    other = {
        **x,
        "force": 50.0 * torch.randn_like(x["force"]),
        "force_mask": torch.ones_like(x["force_mask"]),
    }
    fused = student.compile_inference()
    for run in (student, fused):
        a, b = run(**x), run(**other)
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], torch.zeros_like(a[1]))
    torch.testing.assert_close(fused(**x)[0], student(**x)[0], rtol=1e-5, atol=1e-5)
    seeing = CorrectionStudent(StudentConfig(heads="single"), n_arms=n_arms, d_prefix=32).eval()
    seeing.load_state_dict(student.state_dict())
    # the same weights with the force token do read it
    assert not torch.equal(seeing(**x)[0], seeing(**other)[0])


def test_a_blind_head_needs_the_single_head():
    with pytest.raises(ValueError, match="student.force_input=false .* student.heads=single"):
        StudentConfig(heads="separate", force_input=False)


def test_its_reference_is_the_executed_chunk_and_its_target_the_demonstrated_residual(setup):  # noqa: F811
    cfg, episode, windows, teacher = setup
    a2c2 = OmegaConf.merge(cfg, OmegaConf.load("configs/baselines/a2c2.yaml"))
    base = extract_episode(teacher, episode, windows, cfg)
    s = extract_episode(teacher, episode, windows, a2c2)
    assert (
        s["reference"] - base["reference"]
    ).abs().max() > 1e-3  # the conditioned chunk, not the agnostic one
    # the same schedule and queries
    torch.testing.assert_close(s["cond"], base["cond"], atol=1e-5, rtol=0)
    # the summed target a2c2's one head learns is the demonstrated command's residual from the
    # executed chunk: P(demo(t_j), relative to S_t) + Gamma - P(A_k(t_j)), on the steps the
    # demonstration covers
    pos_t, rot_t, _, _ = states_at(episode, s["time"].numpy())
    demo, mask = demonstrated_chunks(
        episode, s["time"].numpy(), pos_t, rot_t, cfg.student.K, cfg.data.image_hz
    )
    demo = teacher.normalizer.normalize_actions(torch.from_numpy(demo))[..., teacher.pose_index]
    residual = demo + s["gamma"] - s["reference"]
    total = s["demo_force_target"] + s["delay_target"]
    covered = torch.from_numpy(mask)
    torch.testing.assert_close(total[covered], residual[covered], atol=1e-5, rtol=0)
    row = METHODS["a2c2"]
    assert (row.reference_mode, row.executor, row.deploys) == (
        "conditioned",
        {"prediction": "combined"},
        "stage3",
    )
