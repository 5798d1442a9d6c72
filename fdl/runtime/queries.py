"""What a teacher server accepts: the shapes and physical bounds of a query, and what a
client accepts in reply.

    limits = QueryLimits.of(policy)
        # from the served policy: arms, cameras, image size, history length
    socket.setsockopt(zmq.MAXMSGSIZE, limits.max_frame_bytes)
        # before bind: a larger frame is dropped unread
    check_query(message, limits)               # a QueryError naming the first field out of bounds
    check_reply(reference, horizon, action_dim, state_pos, state_rot)
        # the client's check of a served chunk

A query comes from the network, so every field is checked before the policy sees it: the arrays it
must carry with their exact shapes and dtypes (one uint8 image per camera the policy reads, at its
size), finite numbers, positions within POSITION_BOUND_M of the robot base, rotations orthonormal
with determinant +1 within ROTATION_TOLERANCE, wrench samples within WRENCH_BOUND (no robot measures
more), history times finite and increasing and at most the policy's kept history long
(fdl.deploy.inputs.WrenchHistory keeps T + 8 samples), the query time and its seed and index in
range, the instruction a bounded string. The largest frame a query can need sets zmq.MAXMSGSIZE; the
header frame is bounded by HEADER_BYTES.

A reply is checked by the client the same way: a finite chunk of the served shape whose state is the
query's own S_k (a server that answers for another state, or with values no teacher
produces, is refused).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from fdl.conventions.layout import WRENCH_PER_ARM
from fdl.runtime.wire import Message

HEADER_BYTES = 64 * 1024  # the JSON header frame: a query's fields and array specs take under 2 kB
POSITION_BOUND_M = 10.0  # |tcp_pos| of any arm in its base frame
ROTATION_TOLERANCE = 1e-4  # max |R^T R - I| and |det R - 1|
# N and N*m per component: no arm's estimate comes near it (the Panda's joints saturate far below)
WRENCH_BOUND = 1e4
GRIPPER_BOUND = 10.0
TIME_BOUND_S = 1e7  # an episode's time, s
INSTRUCTION_CHARS = 1000
CHUNK_BOUND = 1e4  # |normalized chunk value|: a trained teacher stays within tens
SEED_BOUND = 2**62


class QueryError(ValueError):
    """A query or reply that is out of bounds (one line naming the field)."""


@dataclass(frozen=True)
class QueryLimits:
    """What one policy's queries hold: n_arms, the cameras it reads at image_size, at most
    history_samples wrench samples (WrenchHistory.snapshot: WRENCH_PER_ARM channels per arm)."""

    n_arms: int
    cameras: tuple[str, ...]
    image_size: int
    history_samples: int

    @classmethod
    def of(cls, policy) -> QueryLimits:
        return cls(
            int(policy.n_arms),
            tuple(policy.cameras),
            int(policy.image_size),
            policy.history().length + 8,
        )

    @property
    def max_frame_bytes(self) -> int:
        """The largest frame a valid query has: an image, the history values or the header."""
        image = self.image_size * self.image_size * 3
        history = self.history_samples * self.n_arms * WRENCH_PER_ARM * 8
        return max(HEADER_BYTES, image, history)


def _array(message: Message, name: str, shape: tuple, dtype: str) -> np.ndarray:
    a = message.arrays.get(name)
    if a is None:
        raise QueryError(f"the query lacks the array {name!r}")
    if a.dtype.name != dtype or a.shape != shape:
        raise QueryError(f"{name} must be {dtype} {shape}, got {a.dtype.name} {a.shape}")
    return a


def _finite(name: str, a: np.ndarray, bound: float) -> None:
    if not np.all(np.isfinite(a)):
        raise QueryError(f"{name} holds NaN or inf")
    if a.size and float(np.abs(a).max()) > bound:
        raise QueryError(f"{name} holds {float(np.abs(a).max()):.3g}, beyond the bound {bound:g}")


def _integer(fields: dict, name: str, low: int, high: int) -> None:
    value = fields.get(name)
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value < high:
        raise QueryError(f"field {name} must be an integer in [{low}, {high}), got {value!r}")


def check_rotations(name: str, rot: np.ndarray) -> None:
    """rot (A, 3, 3): rotation matrices within ROTATION_TOLERANCE, else a QueryError."""
    _finite(name, rot, 1.0 + ROTATION_TOLERANCE)
    gram = np.einsum("aji,ajk->aik", rot, rot)
    if (
        float(np.abs(gram - np.eye(3)).max()) > ROTATION_TOLERANCE
        or float(np.abs(np.linalg.det(rot) - 1.0).max()) > ROTATION_TOLERANCE
    ):
        raise QueryError(
            f"{name} is not a rotation (R^T R = I, det R = 1 within {ROTATION_TOLERANCE:g})"
        )


def check_query(message: Message, limits: QueryLimits) -> None:
    """Raise QueryError unless `message` (kind query) is a query `limits`' policy can answer
    (see the module doc)."""
    f, a = message.fields, message.arrays
    t = f.get("t")
    if (
        not isinstance(t, int | float)
        or isinstance(t, bool)
        or not math.isfinite(t)
        or not 0.0 <= t <= TIME_BOUND_S
    ):
        raise QueryError(
            f"field t must be a finite episode time in [0, {TIME_BOUND_S:g}] s, got {t!r}"
        )
    _integer(f, "k", 0, SEED_BOUND)
    _integer(f, "seed", 0, SEED_BOUND)
    instruction = f.get("instruction")
    if not isinstance(instruction, str) or len(instruction) > INSTRUCTION_CHARS:
        raise QueryError(
            f"field instruction must be a string of at most {INSTRUCTION_CHARS} characters"
        )
    arms = limits.n_arms
    _finite("tcp_pos", _array(message, "tcp_pos", (arms, 3), "float64"), POSITION_BOUND_M)
    check_rotations("tcp_rot", _array(message, "tcp_rot", (arms, 3, 3), "float64"))
    _finite("gripper", _array(message, "gripper", (arms,), "float64"), GRIPPER_BOUND)
    size = limits.image_size
    images = sorted(name.removeprefix("image/") for name in a if name.startswith("image/"))
    if images != sorted(limits.cameras):
        raise QueryError(
            f"the query's images {images} are not the cameras the policy reads "
            f"{sorted(limits.cameras)}"
        )
    for camera in limits.cameras:
        _array(message, f"image/{camera}", (size, size, 3), "uint8")
    times = a.get("history_times")
    if times is None or times.dtype.name != "float64" or times.ndim != 1:
        raise QueryError("the query needs history_times, float64 (n,)")
    n = times.shape[0]
    if n > limits.history_samples:
        raise QueryError(
            f"the history holds {n} samples; the policy keeps at most {limits.history_samples}"
        )
    _finite("history_times", times, TIME_BOUND_S)
    if n > 1 and not bool(np.all(np.diff(times) > 0)):
        raise QueryError("history_times must increase")
    _finite(
        "history_values",
        _array(message, "history_values", (n, arms, WRENCH_PER_ARM), "float64"),
        WRENCH_BOUND,
    )
    first = _array(message, "history_first", (), "float64")
    if not (np.isnan(first) or (np.isfinite(first) and 0.0 <= float(first) <= TIME_BOUND_S)):
        raise QueryError("history_first must be NaN (no sample yet) or a finite time")


def check_reply(
    chunk: torch.Tensor,
    state_pos: torch.Tensor,
    state_rot: torch.Tensor,
    horizon: int,
    action_dim: int,
    sent_pos: np.ndarray,
    sent_rot: np.ndarray,
) -> None:
    """Raise QueryError unless a served reference is a finite (horizon, action_dim) chunk within
    CHUNK_BOUND whose state is the one the query sent (sent_pos (A, 3), sent_rot (A, 3, 3))."""
    if tuple(chunk.shape) != (horizon, action_dim):
        raise QueryError(
            f"the served chunk is {tuple(chunk.shape)}, this run's teacher gives ({horizon}, "
            f"{action_dim})"
        )
    _finite("the served chunk", chunk.numpy(), CHUNK_BOUND)
    if not (
        np.array_equal(state_pos.numpy(), sent_pos) and np.array_equal(state_rot.numpy(), sent_rot)
    ):
        raise QueryError("the served chunk is relative to another state than the query's S_k")
