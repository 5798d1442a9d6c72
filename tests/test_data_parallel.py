"""Data-parallel training: each rank's share of an epoch, and a two-process DDP
run on CPU (gloo)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch.utils.data import DataLoader, TensorDataset

from fdl.data.loader import ResumableLoader

ROOT = Path(__file__).resolve().parents[1]


def _order(loader) -> list[int]:
    return [int(i) for batch in loader for i in batch[0]]


def test_ranks_share_one_permutation_and_one_rank_is_the_plain_shuffle():
    data = TensorDataset(torch.arange(11))
    plain = _order(
        DataLoader(data, batch_size=3, shuffle=True, generator=torch.Generator().manual_seed(5))
    )
    assert (
        _order(ResumableLoader(data, batch_size=3, generator=torch.Generator().manual_seed(5)))
        == plain
    )
    shares = [
        _order(
            ResumableLoader(
                data, batch_size=3, generator=torch.Generator().manual_seed(5), rank=r, world_size=2
            )
        )
        for r in (0, 1)
    ]
    assert len(shares[0]) == len(shares[1]) == 6  # 11 padded to 12, half each
    padded = plain + plain[:1]
    assert shares[0] == padded[0::2] and shares[1] == padded[1::2]
    assert sorted(set(shares[0]) | set(shares[1])) == list(range(11))
    with pytest.raises(ValueError, match="rank 2"):
        ResumableLoader(data, batch_size=3, generator=torch.Generator(), rank=2, world_size=2)


@pytest.mark.slow
def test_stage1_trains_on_two_processes_with_ddp(tmp_path):
    fdl = Path(sys.executable).with_name("fdl")
    cmd = [
        str(fdl),
        "train",
        "stage1",
        "smoke",
        "tasks/usb_insertion",
        f"run.root={tmp_path}/runs",
        f"data.root={tmp_path}/data",
        "trainer.devices=2",
        "trainer.strategy=ddp",
        "trainer.threads=1",
        "trainer.progress_bar=false",
    ]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    run = tmp_path / "runs" / "stage1" / "usb_insertion-default-smoke-full"
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["steps"] == 60 and metrics["val/flow_loss"] > 0
    assert (run / "checkpoints" / "last.ckpt").is_file() and (
        run / "checkpoints" / "best.ckpt"
    ).is_file()
