"""Every retrain ablation overlay changes exactly what it claims, and nothing else."""

import pytest

from fdl.ablation_matrix import leaves
from fdl.config import compose
from fdl.training import upstream

CLAIMS = {
    "demo_target": {"targets.force_target": "demo"},
    "zero_wrench_query": {"targets.reference": "zero_wrench"},
    "no_schedule_replay": {"schedule.current_only": True},
    "single_head": {"student.heads": "single"},
    "full_action": {"student.heads": "single", "distill.prediction": "full_action"},
}


@pytest.mark.parametrize("name", sorted(CLAIMS))
def test_overlay_changes_exactly_its_claim_and_names_the_run(name):
    base = leaves(compose(["smoke"]))
    ablated = leaves(compose(["smoke", f"ablations/{name}"]))
    changed = {k: ablated[k] for k in base if ablated[k] != base[k]}
    assert changed == {**CLAIMS[name], "run.variant": name}


def test_only_the_zero_wrench_query_skips_stage_two():
    assert upstream("stage3", compose(["smoke", "ablations/zero_wrench_query"])) == "stage1"
    for name in set(CLAIMS) - {"zero_wrench_query"}:
        assert upstream("stage3", compose(["smoke", f"ablations/{name}"])) == "stage2"


def _batch(k=5, b=4):
    import torch

    from fdl.models.prefix import Prefix

    g = torch.Generator().manual_seed(0)
    return {
        "context": Prefix(torch.randn(b, 6, 32, generator=g), torch.ones(b, 6, dtype=torch.bool)),
        "force": torch.randn(b, 11, 6, generator=g),
        "force_mask": torch.ones(b, 11, dtype=torch.bool),
        "state": torch.randn(b, 10, generator=g),
        "reference": torch.randn(b, k, 9, generator=g),
        "timing": torch.rand(b, 2, generator=g),
        "force_target": torch.randn(b, k, 9, generator=g),
        "delay_target": torch.randn(b, k, 9, generator=g),
        "full_target": torch.randn(b, k, 9, generator=g),
        "step_mask": torch.ones(b, k),
    }


@pytest.mark.parametrize(
    "name, outputs",
    [
        (None, ("force", "delay")),
        ("single_head", ("sum",)),
        ("full_action", ("full",)),
        ("demo_target", ("force", "delay")),
    ],
)
def test_student_module_trains_the_outputs_of_its_variant(name, outputs):
    import torch

    from fdl.stages.student import StudentModule

    cfg = compose(["smoke"] + ([f"ablations/{name}"] if name else []))
    module = StudentModule(cfg, n_arms=1, d_prefix=32)
    batch = _batch()
    pairs = module.pairs(batch)
    assert tuple(pairs) == outputs
    expected = {
        "force": batch["force_target"],
        "delay": batch["delay_target"],
        "full": batch["full_target"],
        "sum": batch["force_target"] + batch["delay_target"],
    }
    for key, (pred, target) in pairs.items():
        assert pred.shape == target.shape and torch.equal(target, expected[key])


def test_demo_target_selects_the_demonstration_force_target_in_the_data():
    import torch

    from fdl.targets.corrections import CorrectionSamples

    shard = {k: v for k, v in _batch().items() if k != "context"}
    shard.update(
        query_prefix=torch.zeros(2, 6, 32),
        query_mask=torch.ones(2, 6, dtype=torch.bool),
        query=torch.tensor([0, 1, 1, 0]),
        demo_force_target=torch.full((4, 5, 9), 7.0),
        contact_force=torch.zeros(4),
        demo_mask=torch.tensor([[True] * 5] * 3 + [[True, True, False, False, False]]),
    )
    teacher_samples, demo_samples = (
        CorrectionSamples([shard], "teacher"),
        CorrectionSamples([shard], "demo"),
    )
    assert torch.equal(teacher_samples.tensors["force_target"], shard["force_target"])
    assert torch.equal(demo_samples.tensors["force_target"], shard["demo_force_target"])
    assert demo_samples.tensors["step_mask"][3].tolist() == [True, True, False, False, False]
    assert torch.equal(
        demo_samples.tensors["delay_target"], teacher_samples.tensors["delay_target"]
    )
