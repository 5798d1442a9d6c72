"""The contract every row of the methods table keeps (fdl.methods): its runs train (a few steps of
every stage it needs, from demonstrations the simulator makes), its policy builds from them, and it
runs a paired episode in the simulator with the outcome fields every table reads. One evaluation of
all the rows, as `fdl eval` runs them."""

import math

import pytest

from fdl.config import compose
from fdl.evaluate import evaluate
from fdl.methods import METHODS, NAMES


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    root = tmp_path_factory.mktemp("contract")
    cfg = compose(
        ["smoke"],
        [
            f"run.root={root}/runs",
            f"data.root={root}/data",
            "data.episodes=4",
            "stage1.max_steps=2",
            "stage1.warmup_steps=1",
            "stage1.val_every_steps=2",
            "stage2.max_steps=2",
            "stage2.warmup_steps=1",
            "stage2.val_every_steps=2",
            "stage3.max_steps=2",
            "stage3.warmup_steps=1",
            "stage3.val_every_steps=2",
            "deploy.time_limit_s=0.4",
            "trainer.threads=1",
        ],
    )
    return evaluate(cfg, list(NAMES), trials=1, out=root / "eval", traces=0, progress=False)


@pytest.mark.parametrize("name", NAMES)
def test_every_method_trains_builds_and_runs_an_episode(report, name):
    rows = [r for r in report["summaries"][name].values()]
    assert len(rows) == 1 and rows[0]["n"] == 1  # one paired trial on the task
    stats = report["statistics"][name]["tasks"]["usb_insertion"]["success_rate"]
    assert stats["n"] == 1 and 0.0 <= stats["low"] <= stats["estimate"] <= stats["high"] <= 1.0
    peak = rows[0]["peak_force_all_n"]["mean"]
    assert peak is not None and math.isfinite(peak) and peak >= 0.0
    if METHODS[name].deploys == "stage3":  # a student ran and read a wrench input (zeroed: 0 N)
        assert rows[0]["student_wrench_input_max_n"] is not None
    if name != "full":
        assert name in report["paired_vs_full"]  # paired with ForceDelta on the same seed
