"""The shuffling training DataLoader whose position is part of the checkpoint, so a resumed run
sees the same batches.

    loader = ResumableLoader(dataset, batch_size=32, generator=torch.Generator().manual_seed(seed),
        collate_fn=...)

The order is exactly that of `DataLoader(dataset, shuffle=True, generator=generator)`: torch's
RandomSampler drawing one `torch.randperm` per epoch from `generator` (and the loader drawing its
base seed from it when an epoch starts). Lightning saves `state_dict()` with every checkpoint and
calls `load_state_dict()` before resuming (its protocol for stateful loaders): the state is the
generator's state when the current epoch started plus the number of batches served in it, and the
resumed epoch replays that epoch's permutation from the first batch not yet served. Data-parallel
(rank, world_size), each rank serves its share of the same permutation; Lightning must not replace
the sampler (Trainer(use_distributed_sampler=False), as fdl.training sets it).
"""

from __future__ import annotations

import itertools
import math

import torch
from torch.utils.data import DataLoader, Dataset, RandomSampler


class _OffsetRandomSampler(RandomSampler):
    """RandomSampler whose next epoch starts `skip` samples into its permutation (once), and,
    data-parallel, one rank's share of it: every rank draws the same permutation (the same seeded
    generator), padded by its first samples to a multiple of world_size, and takes every
    world_size-th sample from its rank on, as torch's DistributedSampler does."""

    def __init__(
        self, data: Dataset, generator: torch.Generator, rank: int = 0, world_size: int = 1
    ):
        super().__init__(data, generator=generator)
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is not one of world_size {world_size}")
        self.skip, self.rank, self.world_size = 0, rank, world_size

    def __len__(self) -> int:
        return math.ceil(len(self.data_source) / self.world_size)

    def __iter__(self):
        skip, self.skip = self.skip, 0
        order = super().__iter__()
        if self.world_size > 1:
            order = list(order)
            order = (order + order[: len(self) * self.world_size - len(order)])[
                self.rank :: self.world_size
            ]
        return itertools.islice(order, skip, None)


class ResumableLoader(DataLoader):
    def __init__(
        self,
        data: Dataset,
        *,
        batch_size: int,
        generator: torch.Generator,
        rank: int = 0,
        world_size: int = 1,
        **kwargs,
    ):
        super().__init__(
            data,
            batch_size=batch_size,
            sampler=_OffsetRandomSampler(data, generator, rank, world_size),
            generator=generator,
            drop_last=False,
            **kwargs,
        )
        self._epoch_start, self._served, self._resume_at = generator.get_state(), 0, 0

    def __iter__(self):
        return self._epoch()

    def _epoch(self):
        """One epoch's batches; the generator state is taken when the first batch is requested."""
        self._epoch_start, self._served, self._resume_at = (
            self.generator.get_state(),
            self._resume_at,
            0,
        )
        self.sampler.skip = self._served * self.batch_size
        for batch in super().__iter__():
            self._served += 1
            yield batch

    def state_dict(self) -> dict:
        if self._served >= len(
            self
        ):  # the epoch is served: the next one starts from the current state
            return {"epoch_start": self.generator.get_state(), "served": 0}
        return {"epoch_start": self._epoch_start, "served": self._served}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["epoch_start"])
        self._resume_at = int(state["served"])
