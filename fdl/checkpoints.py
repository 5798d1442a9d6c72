"""Checkpoint files: always loaded weights-only, and carrying every random state training draws from.

    ckpt = load(path)                                    # every read of a checkpoint file
    Trainer(plugins=[WeightsOnlyIO()], callbacks=[RandomState(), ...])

`load` passes weights_only=True explicitly, which torch honours even with
TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD set, so a crafted pickle never runs; a refused, truncated or
otherwise unreadable file is a CheckpointError naming it and what to do. WeightsOnlyIO is the
CheckpointIO through which Lightning reads the checkpoint it resumes from. RandomState puts the
global torch RNG (flow-matching noise and flow times, dropout) into the checkpoint; the training
loader's generator and position are saved by fdl.data.loader.ResumableLoader.
"""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.plugins.io import TorchCheckpointIO

FIX = "remove it to retrain from scratch, or replace it with a trusted copy (e.g. the run's best.ckpt to resume from there)"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be loaded safely."""


def load(path, map_location="cpu") -> dict:
    """The checkpoint at `path`, unpickled weights-only whatever the environment says."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:  # objects a weights-only load refuses (or garbage)
        reason = str(err).splitlines()[0]
        raise CheckpointError(f"untrusted or corrupt checkpoint: {path} ({reason}); {FIX}") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, ValueError) as err:  # truncated or not a torch file
        raise CheckpointError(f"corrupt checkpoint: {path} ({str(err).splitlines()[0]}); {FIX}") from None


class WeightsOnlyIO(TorchCheckpointIO):
    """Lightning's checkpoint reader and writer, reading through `load` (weights-only, clear errors)."""

    def load_checkpoint(self, path, map_location=None, weights_only=None) -> dict:
        return load(path, map_location=map_location)


class RandomState(Callback):
    """Saves the global torch RNG states with each checkpoint and restores them when training resumes."""

    def __init__(self):
        self._restore: dict | None = None

    def state_dict(self) -> dict:
        cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []
        return {"torch": torch.get_rng_state(), "cuda": cuda}

    def load_state_dict(self, state: dict) -> None:
        self._restore = state  # applied when the loop starts, after everything Lightning sets up

    def on_train_start(self, trainer, pl_module) -> None:
        if self._restore is not None:
            torch.set_rng_state(self._restore["torch"])
            if self._restore["cuda"] and torch.cuda.is_available():
                torch.cuda.set_rng_state_all(self._restore["cuda"])
            self._restore = None
