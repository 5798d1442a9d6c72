"""The inputs of the deployed networks, built from the loop's observations as training builds them.

    h = WrenchHistory(history_s=0.1, rate_hz=100.0, n_arms=A)
        # the causal wrench history F_t (see the class)
    h = force_history(signal, history_s, rate_hz, n_arms)  # of model.force_signal: WrenchHistory or
                                                           # JointTorqueHistory (TA-VLA's J(q)^T w)
    state_vector(obs) -> (1, 10A) float32 absolute state;
    image_batch(obs, cameras, size) -> (1, C, 3, S, S) uint8
    reference_noise(seed, k, (H, Da)) -> eps_k (1, H, Da) of reference query k of a trial
    wrench_input_max(normalizer, force (B, T, Dw), mask (B, T))
        -> per row, the largest physical component received

The wrench history uses the grid and the normalization of training
(fdl.conventions.timing.history_grid / hold_index, T = round(T_F f_c) + 1 samples, oldest first,
causal zero-order hold, left padding masked, then Normalizer.normalize_wrench_history). A
measured-zero history is fdl.conventions.normalizer.measured_zero_history. The loop feeds every
observation to `history.observe(t, obs)`.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import torch

from fdl.conventions.layout import JOINTS_PER_ARM, WRENCH_PER_ARM, pack
from fdl.conventions.normalizer import Normalizer
from fdl.conventions.timing import TIME_EPS, history_grid, hold_index
from fdl.data.joint_torques import external_joint_torques
from fdl.data.schedule import query_noise_seed


class WrenchHistory:
    """The causal estimated-wrench history of training (fdl.data.windows) from samples streamed
    at the control rate.

        h = WrenchHistory(history_s=0.1, rate_hz=100.0, n_arms=A)
        h.append(t, obs["wrench"] (A, 6))              # every control tick, in time order
        h2.load(h.snapshot())                          # h2 (same settings) now answers as h does
        values (T, 6A) float32, mask (T,) bool = h.raw(t)
            # == fdl.data.windows.wrench_histories at t
        force (1, T, 6A), mask (1, T) = h.normalized(t, normalizer)
            # normalize_wrenches(values) * mask

    Only the last T + 8 samples are kept: exact as long as samples come at least at the grid rate
    (the loop appends one per control tick). Grid points before the first sample of the
    episode are padding.
    """

    width = WRENCH_PER_ARM  # channels per arm of a history step

    def __init__(self, history_s: float, rate_hz: float, n_arms: int):
        if not (history_s >= 0 and rate_hz > 0):
            raise ValueError(
                f"history_s must be >= 0 and rate_hz > 0, got {history_s} and {rate_hz}"
            )
        self.history_s, self.rate_hz, self.n_arms = float(history_s), float(rate_hz), int(n_arms)
        self.length = int(round(self.history_s * self.rate_hz)) + 1
        self.reset()

    def reset(self) -> None:
        self._times: deque[float] = deque(maxlen=self.length + 8)
        self._values: deque[np.ndarray] = deque(maxlen=self.length + 8)
        self._first: float | None = None

    def observe(self, t: float, obs: dict) -> None:
        """Append the sample of an observation (the loop's call, every control tick)."""
        self.append(t, obs["wrench"])

    def append(self, t: float, wrench) -> None:
        w = np.asarray(wrench, np.float64)
        if w.shape != (self.n_arms, 6):
            raise ValueError(f"a wrench sample must be ({self.n_arms}, 6), got {w.shape}")
        if not np.all(np.isfinite(w)):
            raise ValueError(
                f"the wrench estimate at t={t:.3f} s contains NaN or inf: {w.tolist()}"
            )
        t = float(t)
        if self._times and t <= self._times[-1] + TIME_EPS:
            raise ValueError(
                f"wrench samples must come in increasing time order: t={t} after {self._times[-1]}"
            )
        if self._first is None:
            self._first = t
        self._times.append(t)
        self._values.append(w.copy())

    def snapshot(self) -> dict[str, np.ndarray]:
        """The kept samples: times (n,) float64, values (n, A, 6) float64 and the episode's first
        sample time first () (NaN before any); `load` on a history of the same settings makes it
        answer exactly as this one does."""
        values = np.stack(self._values) if self._values else np.zeros((0, self.n_arms, 6))
        first = np.nan if self._first is None else self._first
        return {
            "times": np.fromiter(self._times, np.float64, len(self._times)),
            "values": values,
            "first": np.array(first, np.float64),
        }

    def load(self, snapshot: dict[str, np.ndarray]) -> None:
        """Replace the samples by a `snapshot` (of another process's history, e.g. a
        teacher query's)."""
        times, values, first = (
            np.asarray(snapshot[k], np.float64) for k in ("times", "values", "first")
        )
        if times.ndim != 1 or values.shape != (times.size, self.n_arms, 6) or first.shape != ():
            raise ValueError(
                f"a wrench history snapshot holds times (n,), values (n, {self.n_arms}, 6) and "
                f"first (), got {times.shape}, {values.shape} and {first.shape}"
            )
        self.reset()
        for t, w in zip(times.tolist(), values, strict=True):
            self.append(t, w)
        self._first = None if np.isnan(first) else float(first)

    def raw(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(T, DA) float32 unnormalized history at t (0 where padded) and its mask (T,)
        bool, D = `width`."""
        grid = history_grid(np.array([float(t)]), self.history_s, self.rate_hz)[0]
        if not self._times:
            return np.zeros((self.length, self.width * self.n_arms), np.float32), np.zeros(
                self.length, bool
            )
        times = np.fromiter(self._times, np.float64, len(self._times))
        if len(times) == self._times.maxlen and grid[0] < times[0] - TIME_EPS:
            raise ValueError(
                f"a grid from t={grid[0]:.3f} s reaches past the samples this history keeps (from "
                f"t={times[0]:.3f} s): make its history_s cover the grid"
            )
        idx, valid = hold_index(times, grid)
        valid &= grid >= self._first - TIME_EPS
        values = self._signal(idx).reshape(self.length, -1)
        return (values * valid[:, None]).astype(np.float32), valid

    def _signal(self, idx: np.ndarray) -> np.ndarray:
        """(T, A, width) the history's signal at the kept samples `idx` (T,): here the
        wrenches themselves."""
        return np.stack(self._values)[idx]

    def normalized(self, t: float, normalizer: Normalizer) -> tuple[torch.Tensor, torch.Tensor]:
        """(1, T, DA) normalized history (0 where padded) and mask (1, T), as
        stage 3 builds them."""
        values, mask = (torch.from_numpy(x)[None] for x in self.raw(t))
        with torch.no_grad():
            return normalizer.normalize_wrench_history(values, mask), mask


class JointTorqueHistory(WrenchHistory):
    """TA-VLA's input: the causal history of the external joint torques tau = J(q)^T w
    (fdl.data.joint_torques).

        h = JointTorqueHistory(history_s=0.1, rate_hz=100.0, n_arms=A)
        h.append(t, obs["wrench"] (A, 6), obs["q"] (A, 7))
            # or h.observe(t, obs), every control tick
        values (T, 7A), mask (T,) = h.raw(t)
            # == fdl.data.windows.causal_histories of the episode's torque stream

    Each tick's wrench and joint positions are kept; the torques of the T held samples are computed
    in one batched call when the history is read (a teacher query), with the function and kinematics
    that training applied to the recorded streams.
    """

    width = JOINTS_PER_ARM

    def reset(self) -> None:
        super().reset()
        self._q: deque[np.ndarray] = deque(maxlen=self.length + 8)

    def observe(self, t: float, obs: dict) -> None:
        self.append(t, obs["wrench"], obs["q"])

    def append(self, t: float, wrench, q) -> None:
        q = np.asarray(q, np.float64)
        if q.shape != (self.n_arms, JOINTS_PER_ARM) or not np.all(np.isfinite(q)):
            raise ValueError(
                f"joint positions must be finite ({self.n_arms}, {JOINTS_PER_ARM}), got {q.shape}: "
                f"{q.tolist()}"
            )
        super().append(t, wrench)
        self._q.append(q.copy())

    def _signal(self, idx: np.ndarray) -> np.ndarray:
        return external_joint_torques(np.stack(self._q)[idx], np.stack(self._values)[idx])


def force_history(signal: str, history_s: float, rate_hz: float, n_arms: int) -> WrenchHistory:
    """The live history of a teacher's model.force_signal: the wrench, or the
    external joint torques."""
    kinds = {"wrench": WrenchHistory, "joint_torque": JointTorqueHistory}
    if signal not in kinds:
        raise ValueError(f"force signal {signal!r} is not one of {tuple(kinds)}")
    return kinds[signal](history_s, rate_hz, n_arms)


def wrench_input_max(
    normalizer: Normalizer, force: torch.Tensor, mask: torch.Tensor
) -> list[float]:
    """Per row, the largest |component| (N, N*m) of a network wrench input (B, T, Dw), mask (B, T),
    de-normalized, padding excluded: B floats.

    De-normalized in float64 and rounded to 1e-6 (1 uN, far below the 0.2 N estimate noise), so the
    float32 round trip of a measured 0 N reads exactly 0.0; 0.0 for a row whose
    every step is padded.
    """
    raw = (force.double() * normalizer.wrench_std.double() + normalizer.wrench_mean.double()).abs()
    peaks = torch.where(mask.bool()[..., None], raw, -math.inf).amax(dim=(1, 2))
    return [round(p, 6) if p > -math.inf else 0.0 for p in peaks.tolist()]


def state_vector(obs: dict) -> torch.Tensor:
    """(1, 10A) float32 absolute state [p, R as 6D, gripper] per arm from an
    observation (unnormalized)."""
    pos, rot, grip = (
        torch.from_numpy(np.asarray(obs[k], np.float64)) for k in ("tcp_pos", "tcp_rot", "gripper")
    )
    return pack(pos, rot, grip).float()[None]


def stack_rows(rows: list[torch.Tensor]) -> torch.Tensor:
    """Batch-1 tensors -> one batch (the tensor itself for one row: the unbatched
    call is unchanged)."""
    return rows[0] if len(rows) == 1 else torch.cat(rows)


def state_pose(obs: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """S = (tcp_pos (A, 3), tcp_rot (A, 3, 3)) of an observation, float64."""
    return (
        torch.from_numpy(np.asarray(obs["tcp_pos"], np.float64)),
        torch.from_numpy(np.asarray(obs["tcp_rot"], np.float64)),
    )


def image_batch(obs: dict, cameras: tuple[str, ...], size: int) -> torch.Tensor:
    """(1, C, 3, S, S) uint8 from obs["images"] in the training camera order; a clear error for
    a missing camera."""
    images = obs.get("images")
    if images is None:
        raise ValueError(
            f"no camera frame in the observation at t={obs.get('time')}: a teacher query needs one"
        )
    missing = [c for c in cameras if c not in images]
    if missing:
        raise ValueError(
            f"cameras {missing} (data.cameras) are not rendered by this env; it renders "
            f"{sorted(images)}"
        )
    frames = []
    for cam in cameras:
        frame = np.asarray(images[cam])
        if frame.shape != (size, size, 3) or frame.dtype != np.uint8:
            raise ValueError(
                f"camera {cam!r} gives {frame.dtype} {frame.shape}, the models were trained on "
                f"uint8 ({size}, {size}, 3) (data.image_size)"
            )
        frames.append(frame)
    return torch.from_numpy(np.stack(frames).transpose(0, 3, 1, 2).copy())[None]


def reference_noise(seed: int, k: int, shape: tuple[int, ...]) -> torch.Tensor:
    """eps_k (1, H, Da) of reference query k of the trial with this seed (deterministic)."""
    g = torch.Generator().manual_seed(query_noise_seed(int(seed), int(k)))
    return torch.randn((1, *shape), generator=g)
