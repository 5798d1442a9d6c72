"""The training recipe every stage shares beyond its loss: weight averaging and image augmentation.

    callback = weight_averaging(cfg.stage1)
        # a warmed-up EMA at stageN.ema_decay (WarmedUpEMA), or None (0: off)
    images = random_shift(images, pad=4, generator=g)
        # (B, C, 3, S, S) uint8 -> the same, each image shifted

Weight averaging is an exponential moving average on Lightning's WeightAveraging callback whose
decay warms up: the first update copies the weights, the n-th (n >= 2) mixes them in with 1 - d_n,
d_n = min(decay, n / (n + 9)) (the num_updates rule of TensorFlow's ExponentialMovingAverage), so
the first weights of a short run fade in a few hundred steps instead of weighing decay^steps at
its end. The average is updated after every optimizer step, validation and the final validation
run on it, and every checkpoint's `state_dict` holds the average (what evaluation, the teacher
server and the ONNX export load) with the raw weights under `current_model_state` and the
average's count under `averaging_state`, so a resumed run continues both.

Augmentation is a random shift (DrQ, Kostrikov et al. 2020; diffusion_policy's crop): each
camera image is replicate-padded by `pad` pixels and cropped back to its size at an offset drawn
from `generator`, in training only (FlowModule.on_after_batch_transfer); the draws depend on the run
seed and the global step alone, so a resumed run draws what an uninterrupted one does.
"""

from __future__ import annotations

from functools import partial

import torch
import torch.nn.functional as F
from lightning.pytorch.callbacks import WeightAveraging


def warmed_up_decay(decay: float, updates: int) -> float:
    """The decay of the `updates`-th update (2, 3, ...; the first copies the weights):
    min(decay, updates / (updates + 9))."""
    return min(decay, updates / (updates + 9))


def ema_update(
    averaged: list[torch.Tensor],
    current: list[torch.Tensor],
    num_averaged: torch.Tensor,
    decay: float,
) -> None:
    """torch.optim.swa_utils.AveragedModel's multi_avg_fn: one more update of a group of averaged
    tensors of one device and dtype, in place (`num_averaged` updates so far, the first of which
    copied the weights; the decay is computed once per group); integer buffers (counters) take the
    current values."""
    if not averaged[0].is_floating_point():
        for a, c in zip(averaged, current, strict=True):
            a.copy_(c)
        return
    torch._foreach_lerp_(averaged, current, 1.0 - warmed_up_decay(decay, int(num_averaged) + 1))


class WarmedUpEMA(WeightAveraging):
    """Lightning's weight averaging with the warmed-up exponential moving average (module
    docstring), updated after every optimizer step, buffers averaged too."""

    def __init__(self, decay: float):
        super().__init__(use_buffers=True, multi_avg_fn=partial(ema_update, decay=decay))


def weight_averaging(optim_cfg) -> WarmedUpEMA | None:
    """The stage's EMA callback (decay optim_cfg.ema_decay), or None when the decay is 0."""
    decay = float(optim_cfg.ema_decay)
    return WarmedUpEMA(decay) if decay > 0 else None


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator) -> torch.Tensor:
    """(B, C, 3, S, S) images, each (sample, camera) shifted by up to `pad` pixels in x and y
    (replicate padding), in the input's dtype; `pad` 0 returns the input itself."""
    if pad <= 0:
        return images
    b, c, ch, h, w = images.shape
    flat = images.reshape(b * c, ch, h, w)
    padded = F.pad(flat.float(), (pad, pad, pad, pad), mode="replicate")
    dy, dx = (
        torch.randint(0, 2 * pad + 1, (b * c,), generator=generator, device=generator.device)
        for _ in range(2)
    )
    rows = (dy[:, None] + torch.arange(h, device=images.device))[:, None, :, None]  # (N, 1, h, 1)
    cols = (dx[:, None] + torch.arange(w, device=images.device))[:, None, None, :]  # (N, 1, 1, w)
    n = torch.arange(b * c, device=images.device)[:, None, None, None]
    shifted = padded[n, torch.arange(ch, device=images.device)[None, :, None, None], rows, cols]
    return (
        shifted.round().to(images.dtype).reshape(b, c, ch, h, w)
        if not images.is_floating_point()
        else shifted.reshape(b, c, ch, h, w)
    )
