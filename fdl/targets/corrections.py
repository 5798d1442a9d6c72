"""Stage-3 data: schedule replay and paired targets on top of the shared episode loading and split.

`CorrectionDataModule` is the DemoDataModule of stage 3: the same episodes, split and (teacher's)
normalizer, but its samples are correction times of the fixed per-episode schedules, with the
targets extracted once by the frozen teacher (fdl.targets.extract) and replayed identically in
every epoch. Batches:
  context (Prefix of the selected query: tokens (B, N, d), mask (B, N)), force (B, T, 6A),
  force_mask (B, T), state (B, 10A), reference (B, K, 9A), timing (B, 2),
  force_target / delay_target / full_target (B, K, 9A), step_mask (B, K),
  contact_force (B,), cache_age (B,)
"""

from __future__ import annotations

from pathlib import Path

import torch
from omegaconf import DictConfig
from torch.utils.data import Dataset

from fdl.data.datamodule import DemoDataModule
from fdl.models.prefix import Prefix
from fdl.models.temporal_teacher import TemporalTeacher
from fdl.runs import write_json_atomic
from fdl.targets.extract import ceiling, ensure_targets, load_shard

SAMPLE_KEYS = (
    "force",
    "force_mask",
    "state",
    "reference",
    "timing",
    "force_target",
    "delay_target",
    "full_target",
    "step_mask",
    "contact_force",
    "cache_age",
)


class CorrectionSamples(Dataset):
    """Correction samples of several episodes; the query prefixes live once in a shared table."""

    def __init__(self, shards: list[dict], force_target: str):
        offsets, total = [], 0
        for shard in shards:
            offsets.append(total)
            total += shard["query_prefix"].shape[0]
        self.prefix_tokens = torch.cat([s["query_prefix"] for s in shards])
        self.prefix_mask = torch.cat([s["query_mask"] for s in shards])
        self.query = torch.cat([s["query"] + off for s, off in zip(shards, offsets, strict=True)])
        demo = force_target == "demo"
        self.tensors = {
            "force": torch.cat([s["force"] for s in shards]),
            "force_mask": torch.cat([s["force_mask"] for s in shards]),
            "state": torch.cat([s["state"] for s in shards]),
            "reference": torch.cat([s["reference"] for s in shards]),
            "timing": torch.cat([s["timing"] for s in shards]),
            "force_target": torch.cat(
                [s["demo_force_target" if demo else "force_target"] for s in shards]
            ),
            "delay_target": torch.cat([s["delay_target"] for s in shards]),
            "full_target": torch.cat([s["full_target"] for s in shards]),
            "step_mask": torch.cat(
                [s["demo_mask"] if demo else torch.ones_like(s["demo_mask"]) for s in shards]
            ),
            "contact_force": torch.cat([s["contact_force"] for s in shards]),
            "cache_age": torch.cat([s["timing"][:, 0] for s in shards]),
        }

    def __len__(self) -> int:
        return len(self.query)

    def __getitem__(self, index: int) -> int:
        return index  # rows are gathered per batch in `collate`

    def collate(self, indices: list[int]) -> dict:
        idx = torch.as_tensor(indices)
        q = self.query[idx]
        batch = {k: v[idx] for k, v in self.tensors.items()}
        batch["context"] = Prefix(self.prefix_tokens[q], self.prefix_mask[q])
        return batch


class CorrectionDataModule(DemoDataModule):
    def __init__(self, cfg: DictConfig, teacher: TemporalTeacher, teacher_ckpt: Path):
        if teacher.force_signal != "wrench":
            raise ValueError(
                f"stage 3 distils a wrench-conditioned teacher; {teacher_ckpt} conditions on "
                f"model.force_signal={teacher.force_signal} (ta_vla), which is executed directly "
                "from stage 1"
            )
        super().__init__(cfg, normalizer_state=teacher.normalizer.state_dict(), vocab=teacher.vocab)
        self.teacher, self.teacher_ckpt = teacher, Path(teacher_ckpt)

    def build_sets(self):
        ids = self.train_episodes + self.val_episodes
        windows = dict(zip(ids, self.train_windows + self.val_windows, strict=True))
        episodes = {i: self.episodes[i] for i in ids}
        self.targets_dir = ensure_targets(
            self.cfg,
            self.teacher,
            self.teacher_ckpt,
            episodes,
            windows,
            progress=self.cfg.trainer.progress_bar,
        )
        shards = {i: load_shard(self.targets_dir, episodes[i].seed) for i in ids}
        self.ceiling = ceiling([shards[i] for i in self.train_episodes])
        write_json_atomic(self.targets_dir / "ceiling.json", self.ceiling)
        force_target = self.cfg.targets.force_target
        return (
            CorrectionSamples([shards[i] for i in self.train_episodes], force_target),
            CorrectionSamples([shards[i] for i in self.val_episodes], force_target),
        )
