"""Force sensitivity analysis: contact-force stratification, probe wiring, and zero sensitivity
without a force input."""

import pytest
import torch

from fdl.analysis import force_sensitivity
from fdl.analysis.force_sensitivity import (
    BINS,
    METRICS,
    PROBES,
    analyze,
    force_bin,
    markdown_table,
    stratify,
)
from fdl.cli import build_parser
from fdl.config import compose
from fdl.models.language import InstructionTokenizer
from fdl.models.temporal_teacher import TemporalTeacher, random_batch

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
    "adapter.rank=4",
]
FORCES = [
    0.2,
    1.5,
    3.5,
    5.5,
    8.0,
    0.9,
    3.0,
    7.0,
]  # expected bins: free, 1-3, 3-5, 5-7, >=7, free, 3-5, >=7


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def tiny_teacher(*overlays, seed=0) -> TemporalTeacher:
    torch.manual_seed(seed)
    cfg = compose(["smoke", *overlays], TINY)
    teacher = TemporalTeacher.from_config(cfg, VOCAB, n_arms=1, n_cameras=len(cfg.data.cameras))
    g = torch.Generator().manual_seed(seed)
    teacher.normalizer.fit(
        torch.randn(64, 10, generator=g),
        torch.randn(64, 10, generator=g) * 0.01,
        torch.randn(64, 6, generator=g) * 3.0,
    )
    return teacher.eval().requires_grad_(False)


def batch_of(teacher, seed=0):
    b = random_batch(
        teacher, len(FORCES), image_size=16, generator=torch.Generator().manual_seed(seed)
    )
    b["contact_force"] = torch.tensor(FORCES)
    return b


def split(batch, at):
    return [{k: v[:at] for k, v in batch.items()}, {k: v[at:] for k, v in batch.items()}]


def test_force_bins_have_half_open_edges():
    forces = torch.tensor([0.0, 0.999, 1.0, 2.999, 3.0, 4.99, 5.0, 6.99, 7.0, 40.0])
    assert force_bin(forces).tolist() == [0, 0, 1, 1, 2, 2, 3, 3, 4, 4]
    assert BINS[0] == "free" and len(BINS) == 5
    with pytest.raises(ValueError, match="NaN"):
        force_bin(torch.tensor([1.0, float("nan")]))
    groups = stratify({"pose_norm": torch.arange(10.0).numpy()}, forces)
    assert [groups[b]["count"] for b in BINS] == [2, 2, 2, 2, 2]
    assert groups["free"]["pose_norm"] == {"mean": 0.5, "median": 0.5}
    assert groups[">=7N"]["pose_norm"]["mean"] == 8.5
    assert groups["contact"]["count"] == 8 and groups["all"]["count"] == 10
    empty = stratify({"pose_norm": torch.zeros(1).numpy()}, torch.tensor([0.1]))
    assert empty["5-7N"] == {"count": 0, "pose_norm": {"mean": None, "median": None}}


def test_windows_land_in_their_bins_and_batching_does_not_change_the_report():
    teacher = tiny_teacher()
    batch = batch_of(teacher)
    report = analyze(teacher, [batch], seed=3)
    counts = {name: report["agnostic"]["groups"][name]["count"] for name in BINS}
    assert counts == {"free": 2, "1-3N": 1, "3-5N": 2, "5-7N": 1, ">=7N": 2}
    assert report["windows"] == 8 and report["measured_zero"]["groups"]["contact"]["count"] == 6
    # the per-window values are the ones of window_sensitivity on that bin's windows
    g = torch.Generator().manual_seed(3 + 424_242)
    eps = torch.stack([torch.randn(6, 10, generator=g) for _ in FORCES])
    per_window = force_sensitivity.window_sensitivity(teacher, batch, eps)
    free = torch.tensor([0, 5])
    for probe in PROBES:
        for metric in METRICS:
            stats = report[probe]["groups"]["free"][metric]
            assert stats["mean"] == pytest.approx(
                per_window[probe][metric][free].double().mean().item(), rel=1e-6
            )
            assert stats["mean"] > 0  # this teacher reads the wrench: both probes move the chunk
    # eps follow the window order, not the batches
    again = analyze(teacher, split(batch, 3), seed=3)
    for probe in PROBES:
        for name in (*BINS, "all"):
            for metric in METRICS:
                a, b = (
                    report[probe]["groups"][name][metric]["mean"],
                    again[probe]["groups"][name][metric]["mean"],
                )
                assert a == pytest.approx(b, rel=1e-4, abs=1e-9)
    table = markdown_table(report)
    # after the header: one row per bin, "contact" and "all"
    assert table.count("\n| ") == len(BINS) + 2


def test_sensitivity_is_zero_without_a_force_input():
    teacher = tiny_teacher("baselines/no_force_vla")
    assert teacher.force_encoder is None and teacher.null_force is None
    assert torch.count_nonzero(teacher.adapter.w_out.weight) == 0
    report = analyze(teacher, split(batch_of(teacher), 5))
    for probe in PROBES:
        for name in (*BINS, "contact", "all"):
            for metric in METRICS:
                assert report[probe]["groups"][name][metric]["mean"] == 0.0, (probe, name, metric)
    # with a trained-looking adapter the agnostic mode moves, the measured zero (no encoder
    # to read it) does not
    with torch.no_grad():
        teacher.adapter.w_out.weight.normal_()
    moved = analyze(teacher, [batch_of(teacher)])
    assert moved["agnostic"]["groups"]["all"]["pose_norm"]["mean"] > 0
    assert moved["measured_zero"]["groups"]["all"]["pose_norm"]["mean"] == 0.0


def test_analyze_command_parses():
    args = build_parser().parse_args(["analyze", "force-sensitivity", "smoke", "run.root=/tmp/x"])
    assert args.analysis == "force-sensitivity" and args.config == ["smoke", "run.root=/tmp/x"]
