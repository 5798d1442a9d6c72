"""Checkpoint files: always loaded weights-only, verified, and carrying every random state
training draws from.

    ckpt = load(path)                                    # every read of a checkpoint file
    Trainer(plugins=[WeightsOnlyIO()], callbacks=[RandomState(), ...])

`load` passes weights_only=True explicitly, which torch honours even with
TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD set, so a crafted pickle never runs; a refused, truncated or
otherwise unreadable file is a CheckpointError naming it and what to do. Every checkpoint is written
with a content digest beside it (fdl.digests: last.ckpt.sha256), which `load` verifies first, and a
checkpoint whose weights hold NaN or inf is refused. WeightsOnlyIO is the CheckpointIO through which
Lightning writes every checkpoint and reads the one it resumes from. RandomState puts the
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

from fdl.digests import DigestError, remove_digest, verify, write_digest

FIX = (
    "remove it to retrain from scratch, or replace it with a trusted copy (e.g. the run's "
    "best.ckpt to resume from there)"
)


class CheckpointError(ValueError):
    """A checkpoint file that cannot be loaded safely."""


def load(path, map_location="cpu") -> dict:
    """The checkpoint at `path`, verified against its digest, unpickled weights-only whatever the
    environment says, its weights finite."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        verify(path, FIX)
    except DigestError as err:
        raise CheckpointError(str(err)) from None
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:  # objects a weights-only load refuses (or garbage)
        reason = str(err).splitlines()[0]
        raise CheckpointError(
            f"untrusted or corrupt checkpoint: {path} ({reason}); {FIX}"
        ) from None
    except (
        RuntimeError,
        EOFError,
        zipfile.BadZipFile,
        ValueError,
    ) as err:  # truncated or not a torch file
        raise CheckpointError(
            f"corrupt checkpoint: {path} ({str(err).splitlines()[0]}); {FIX}"
        ) from None
    for name, value in (ckpt.get("state_dict") or {}).items():
        if (
            torch.is_tensor(value)
            and value.is_floating_point()
            and not bool(torch.isfinite(value).all())
        ):
            raise CheckpointError(
                f"checkpoint {path} holds non-finite weights ({name}): a diverged or corrupt run; "
                f"{FIX}"
            )
    return ckpt


class WeightsOnlyIO(TorchCheckpointIO):
    """Lightning's checkpoint reader and writer: every file written with its digest, read through
    `load` (verified, weights-only, clear errors)."""

    def save_checkpoint(self, checkpoint: dict, path, storage_options=None) -> None:
        super().save_checkpoint(checkpoint, path, storage_options)
        write_digest(path)

    def remove_checkpoint(self, path) -> None:
        super().remove_checkpoint(path)
        remove_digest(path)

    def load_checkpoint(self, path, map_location=None, weights_only=None) -> dict:
        return load(path, map_location=map_location)


class RandomState(Callback):
    """Saves the global torch RNG states with each checkpoint and restores them when
    training resumes."""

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
