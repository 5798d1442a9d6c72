"""The LightningDataModule shared by all stages: demonstrations on
disk -> normalized window batches.

prepare_data collects the dataset if it holds fewer episodes than configured (collection resumes);
setup loads the first `data.episodes` episodes in seed order, splits them by episode (seeded),
builds every frame's window (fdl.data.windows), fits the normalizer on the training episodes and
normalizes once. Batches follow the teacher's contract:
  images (B, C, 3, S, S) uint8, tokens/token_mask (B, L), state (B, 10A), force (B, T, DA) with
  force_mask (B, T), actions (B, H, 10A) with action_mask (B, H), and metadata episode (B,),
  time (B,), contact_force (B,); with model.torque_head also future_force (B, H, DA), the normalized
  force signal at the chunk's step times. D is model.force_signal's width per arm: 6 (wrench) or 7
  (joint torques, computed from the recorded wrench and joint positions when the windows are built,
  fdl.data.joint_torques); the normalizer's wrench statistics are fitted on that signal.
"""

from __future__ import annotations

import functools
from pathlib import Path

import lightning as L
import numpy as np
import torch
from omegaconf import DictConfig
from torch.utils.data import DataLoader, TensorDataset

from fdl.conventions.layout import FORCE_PER_ARM, PER_ARM
from fdl.conventions.normalizer import Normalizer
from fdl.data.loader import ResumableLoader
from fdl.data.windows import EpisodeWindows, episode_windows
from fdl.models.language import InstructionTokenizer
from sim.dataset import Dataset, Expected
from sim.recorder import RecorderConfig, collect

BATCH_KEYS = (
    "images",
    "tokens",
    "token_mask",
    "state",
    "force",
    "force_mask",
    "actions",
    "action_mask",
    "episode",
    "time",
    "contact_force",
)
# the torque head's target, after BATCH_KEYS when model.torque_head is set
FUTURE_KEY = "future_force"
REQUIRED_KEYS = (
    "images/time",
    "proprio/tcp_pos",
    "proprio/tcp_rot",
    "proprio/gripper",
    "proprio/q",
    "wrench/estimated",
    "wrench/true",
    "action/pos",
    "action/rot",
    "action/gripper",
)


def dataset_dir(cfg: DictConfig) -> Path:
    """Where the demonstrations of this config live: one directory per task, variant, image size and
    controller (`-unguarded`: collected with data.approach_guard = false)."""
    unguarded = "" if cfg.data.approach_guard else "-unguarded"
    return (
        Path(cfg.data.root)
        / f"{cfg.task.name}-{cfg.task.variant}-{cfg.data.image_size}px{unguarded}"
    )


def ensure_dataset(cfg: DictConfig, progress: bool = True) -> Path:
    """Collect (or extend, resuming) the dataset of this config until it holds
    `data.episodes` episodes."""
    path = dataset_dir(cfg)
    have = len(Dataset(path)) if (path / "dataset.json").is_file() else 0
    if have < cfg.data.episodes:
        collect(
            cfg.task.name,
            cfg.data.episodes,
            path,
            variant=cfg.task.variant,
            workers=cfg.data.collect_workers,
            seed=cfg.data.collect_seed,
            progress=progress,
            config=RecorderConfig.with_image_size(cfg.data.image_size, cfg.data.approach_guard),
        )
    return path


def split_episodes(n: int, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Episode-level train/val split: (train indices, val indices), both sorted; at
    least one of each."""
    if n < 2:
        raise ValueError(
            f"need at least 2 episodes for a train/val split, got {n}: raise data.episodes"
        )
    order = np.random.default_rng(seed).permutation(n)
    n_val = min(max(1, int(round(n * val_fraction))), n - 1)
    return sorted(order[n_val:].tolist()), sorted(order[:n_val].tolist())


class DemoDataModule(L.LightningDataModule):
    def __init__(
        self, cfg: DictConfig, normalizer_state: dict | None = None, vocab: list[str] | None = None
    ):
        """`normalizer_state`/`vocab` from a checkpoint reuse its statistics
        instead of refitting."""
        super().__init__()
        self.cfg = cfg
        self._normalizer_state, self._vocab = normalizer_state, vocab
        self.normalizer: Normalizer | None = None
        self.tokenizer: InstructionTokenizer | None = None
        self.train_windows: list[EpisodeWindows] = []
        self.val_windows: list[EpisodeWindows] = []

    def prepare_data(self) -> None:
        ensure_dataset(self.cfg, progress=self.cfg.trainer.progress_bar)

    def load_dataset(self) -> Dataset:
        d = self.cfg.data
        dataset = Dataset(dataset_dir(self.cfg), task=self.cfg.task.name)
        dataset.validate(
            Expected(
                task=self.cfg.task.name,
                variant=self.cfg.task.variant,
                control_hz=d.control_hz,
                image_hz=d.image_hz,
                cameras=tuple(d.cameras),
                image_size=(d.image_size, d.image_size),
                approach_guard=d.approach_guard,
                keys=REQUIRED_KEYS,
            )
        )
        if len(dataset) < d.episodes:
            raise ValueError(
                f"dataset {dataset.path} has {len(dataset)} episodes, the config asks for "
                f"{d.episodes}; run `fdl collect` (or any `make stage*`, which collects) to "
                "extend it"
            )
        return dataset

    def setup(self, stage: str | None = None) -> None:
        if self.normalizer is not None:
            return
        d, m = self.cfg.data, self.cfg.model
        dataset = self.load_dataset()
        self.episodes = episodes = [dataset.load(i) for i in range(d.episodes)]
        self.n_arms = episodes[0].n_arms
        train_idx, val_idx = split_episodes(len(episodes), d.val_fraction, d.split_seed)
        self.train_episodes, self.val_episodes = train_idx, val_idx

        def windows(i):
            return episode_windows(
                episodes[i],
                tuple(d.cameras),
                m.horizon,
                d.force_history_s,
                d.control_hz,
                d.image_hz,
                m.force_signal,
                future=m.torque_head,
            )

        self.train_windows = [windows(i) for i in train_idx]
        self.val_windows = [windows(i) for i in val_idx]
        self.tokenizer = (
            InstructionTokenizer(self._vocab)
            if self._vocab
            else InstructionTokenizer.from_instructions(
                [episodes[i].instruction for i in train_idx]
            )
        )
        self.instructions = [e.instruction for e in episodes]
        self.normalizer = Normalizer(
            PER_ARM * self.n_arms,
            PER_ARM * self.n_arms,
            FORCE_PER_ARM[m.force_signal] * self.n_arms,
        )
        if self._normalizer_state is not None:
            self.normalizer.load_state_dict(self._normalizer_state)
        else:
            self._fit_normalizer()
        self.train_set, self.val_set = self.build_sets()

    def build_sets(self):
        """(train, val) datasets of this stage: the frame windows (stages 1 and 2)."""
        return (
            self._tensors(self.train_windows, self.train_episodes),
            self._tensors(self.val_windows, self.val_episodes),
        )

    def _fit_normalizer(self) -> None:
        w = self.train_windows
        states = torch.from_numpy(np.concatenate([x.state for x in w]))
        actions = torch.from_numpy(np.concatenate([x.actions[x.action_mask] for x in w]))
        wrenches = torch.from_numpy(np.concatenate([x.force[:, -1] for x in w]))
        self.normalizer.fit(states, actions, wrenches)

    def _tensors(self, windows: list[EpisodeWindows], episode_ids: list[int]) -> TensorDataset:
        norm = self.normalizer
        cat = lambda name: torch.from_numpy(np.concatenate([getattr(x, name) for x in windows]))  # noqa: E731
        instr = [
            self.instructions[e] for e, x in zip(episode_ids, windows, strict=True) for _ in x.time
        ]
        tokens, token_mask = self.tokenizer.encode(instr, self.cfg.model.max_instruction_tokens)
        force_mask = cat("force_mask")
        with torch.no_grad():
            force = norm.normalize_wrenches(cat("force")) * force_mask[..., None]
            tensors = {
                "images": cat("images"),
                "tokens": tokens,
                "token_mask": token_mask,
                "state": norm.normalize_states(cat("state")),
                "force": force,
                "force_mask": force_mask,
                "actions": norm.normalize_actions(cat("actions")),
                "action_mask": cat("action_mask"),
                "episode": torch.tensor(
                    [e for e, x in zip(episode_ids, windows, strict=True) for _ in x.time]
                ),
                "time": cat("time").float(),
                "contact_force": cat("contact_force"),
            }
            if self.cfg.model.torque_head:
                tensors[FUTURE_KEY] = norm.normalize_wrenches(cat("future_force"))
        return TensorDataset(*(tensors[k] for k in batch_keys(self.cfg)))

    def _loader(self, data: TensorDataset, shuffle: bool) -> DataLoader:
        """Shuffled (seeded, resumable mid-epoch: fdl.data.loader) for training, in
        order for validation."""
        kwargs = dict(
            batch_size=self.cfg.data.batch_size,
            generator=torch.Generator().manual_seed(self.cfg.run.seed),
            num_workers=self.cfg.data.num_workers,
            collate_fn=getattr(
                data, "collate", functools.partial(collate, keys=batch_keys(self.cfg))
            ),
        )
        if (
            not shuffle
        ):  # every rank validates on all of it (the same figures on each, averaged by sync_dist)
            return DataLoader(data, shuffle=False, drop_last=False, **kwargs)
        # data-parallel: this rank's share of each epoch (None outside a Trainer)
        trainer = self.trainer
        rank, world = (trainer.global_rank, trainer.world_size) if trainer is not None else (0, 1)
        return ResumableLoader(data, rank=rank, world_size=world, **kwargs)

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_set, shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_set, shuffle=False)


def batch_keys(cfg: DictConfig) -> tuple[str, ...]:
    """The keys of a window batch under this config: BATCH_KEYS, then future_force with
    model.torque_head."""
    return BATCH_KEYS + ((FUTURE_KEY,) if cfg.model.torque_head else ())


def collate(
    rows: list[tuple[torch.Tensor, ...]], keys: tuple[str, ...] = BATCH_KEYS
) -> dict[str, torch.Tensor]:
    """TensorDataset rows -> the batch dict of `keys` (batch_keys)."""
    return {key: torch.stack([row[i] for row in rows]) for i, key in enumerate(keys)}
