"""Training samples of the implicit_rdp policy (slow_fast): the teacher's frame windows with the
chunk's own wrench stream as the force input, and the virtual targets of its steps.

    dm = ImplicitRDPDataModule(cfg)
        # a DemoDataModule: the same episodes, split and normalizer; batches are
        # BATCH_KEYS with force (B, Ls, 6A), force_mask (B, Ls) the chunk's wrench
        # stream, plus virtual_target (B, H, 9A)
    force, mask = wrench_streams(episode, times, stream)                      # (N, Ls, 6A), (N, Ls)
    targets = virtual_targets(episode, times, state_pos, state_rot, stream, k_translation,
        k_rotation)   # (N, H, 10A)

Teacher forcing. The stream of the chunk queried at frame time t is the recorded estimated wrench on
the grid of fdl.conventions.timing.ChunkForceStream (from t - T_F to the chunk's last step), causal
zero-order hold, left padding masked; past the episode's last sample the last one is held, as
deployment holds the latest sample for the not yet measured part of a chunk.

Virtual targets. At each step time t_j the recorded TCP pose (p, R) and estimated wrench w = [f;
tau] (on the end effector, base frame) give the rest pose of the Cartesian impedance spring that
holds that wrench: the controller commands F = K_t (p_cmd - p) and K_r log(R_cmd R^T)
(sim.controller), so at equilibrium with the contact
    p_vt = p - f / K_t,   R_vt = Exp(-tau / K_r) R,
expressed like an action, relative to the chunk's state S_t (fdl.conventions.layout.to_relative). In
quasi-static contact it is the command the demonstrator gave; in free space the measured pose.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torch.utils.data import TensorDataset

from fdl.conventions.layout import pose_indices, to_relative
from fdl.conventions.timing import ChunkForceStream, hold_index
from fdl.data.datamodule import BATCH_KEYS, DemoDataModule
from fdl.data.windows import EpisodeWindows, interpolate_pose, wrench_histories

KEYS = BATCH_KEYS + ("virtual_target",)


def wrench_streams(
    episode, times: np.ndarray, stream: ChunkForceStream
) -> tuple[np.ndarray, np.ndarray]:
    """The chunk wrench streams of chunks queried at (N,) times: values (N, Ls, 6A) (0 where
    padded), mask (N, Ls)."""
    return wrench_histories(
        episode, np.asarray(times, np.float64) + stream.lead_s, stream.window_s, stream.rate_hz
    )


def virtual_targets(
    episode,
    times: np.ndarray,
    state_pos: np.ndarray,
    state_rot: np.ndarray,
    stream: ChunkForceStream,
    k_translation: float,
    k_rotation: float,
) -> np.ndarray:
    """(N, H, 10A) float32 virtual targets at t_j = t + (j-1)/f_A relative to the states (N, A,
    3), (N, A, 3, 3)."""
    steps = (
        np.asarray(times, np.float64)[:, None]
        + np.arange(stream.horizon)[None, :] / stream.image_hz
    ).ravel()
    pos, rot, grip = interpolate_pose(
        episode["proprio/time"],
        episode["proprio/tcp_pos"],
        episode["proprio/tcp_rot"],
        episode["proprio/gripper"],
        steps,
    )
    idx, _ = hold_index(episode["wrench/time"], steps)
    wrench = episode["wrench/estimated"][idx]  # (N H, A, 6)
    turn = (
        Rotation.from_rotvec(-wrench[..., 3:].reshape(-1, 3) / k_rotation)
        .as_matrix()
        .reshape(rot.shape)
    )
    shape = (len(times), stream.horizon)
    relative = to_relative(
        torch.from_numpy(state_pos)[:, None],
        torch.from_numpy(state_rot)[:, None],
        torch.from_numpy(pos - wrench[..., :3] / k_translation).unflatten(0, shape),
        torch.from_numpy(turn @ rot).unflatten(0, shape),
        torch.from_numpy(grip).unflatten(0, shape),
    )
    return relative.numpy().astype(np.float32)


class NamedTensors(TensorDataset):
    """A TensorDataset whose batches are dicts of its named tensors."""

    def __init__(self, tensors: dict[str, torch.Tensor]):
        super().__init__(*tensors.values())
        self.keys = tuple(tensors)

    def collate(self, rows: list[tuple[torch.Tensor, ...]]) -> dict[str, torch.Tensor]:
        return {key: torch.stack([row[i] for row in rows]) for i, key in enumerate(self.keys)}


class ImplicitRDPDataModule(DemoDataModule):
    """The stage-1 data of model.architecture = implicit_rdp (see the module doc)."""

    def build_sets(self):
        d, m = self.cfg.data, self.cfg.model
        self.stream = ChunkForceStream(
            float(d.force_history_s), int(m.horizon), float(d.image_hz), float(d.control_hz)
        )
        return (
            self._samples(self.train_windows, self.train_episodes),
            self._samples(self.val_windows, self.val_episodes),
        )

    def _samples(self, windows: list[EpisodeWindows], episode_ids: list[int]) -> NamedTensors:
        k = self.cfg.model.implicit_rdp
        tensors = dict(zip(BATCH_KEYS, self._tensors(windows, episode_ids).tensors, strict=True))
        streams = [
            wrench_streams(self.episodes[e], w.time, self.stream)
            for e, w in zip(episode_ids, windows, strict=True)
        ]
        targets = np.concatenate(
            [
                virtual_targets(
                    self.episodes[e],
                    w.time,
                    w.state_pos,
                    w.state_rot,
                    self.stream,
                    float(k.stiffness_translation),
                    float(k.stiffness_rotation),
                )
                for e, w in zip(episode_ids, windows, strict=True)
            ]
        )
        mask = torch.from_numpy(np.concatenate([s[1] for s in streams]))
        with torch.no_grad():
            tensors["force"] = self.normalizer.normalize_wrench_history(
                torch.from_numpy(np.concatenate([s[0] for s in streams])), mask
            )
            tensors["force_mask"] = mask
            pose = pose_indices(self.n_arms)
            tensors["virtual_target"] = self.normalizer.normalize_actions(
                torch.from_numpy(targets)
            )[..., pose]
        return NamedTensors(tensors)
