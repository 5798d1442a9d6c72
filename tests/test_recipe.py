"""The shared training recipe (fdl.stages.recipe): the random image shift is a seeded crop of the
padded image, applied to training batches only; the weight average's checkpoint contract is tested
with the runs (tests/test_runs.py)."""

import types
from functools import partial

import pytest
import torch
import torch.nn.functional as F

from fdl.stages.recipe import ema_update, random_shift, warmed_up_decay, weight_averaging


def images(seed=0, b=3, c=2, s=8):
    return torch.randint(
        0, 256, (b, c, 3, s, s), generator=torch.Generator().manual_seed(seed), dtype=torch.uint8
    )


def test_a_shift_is_a_crop_of_the_replicate_padded_image_at_a_seeded_offset():
    x, pad = images(), 2
    out = random_shift(x, pad, torch.Generator().manual_seed(5))
    assert out.shape == x.shape and out.dtype == x.dtype
    padded = F.pad(x.reshape(6, 3, 8, 8).float(), (pad,) * 4, mode="replicate").to(torch.uint8)
    offsets = set()
    for i, image in enumerate(out.reshape(6, 3, 8, 8)):
        found = [
            (dy, dx)
            for dy in range(2 * pad + 1)
            for dx in range(2 * pad + 1)
            if torch.equal(padded[i, :, dy : dy + 8, dx : dx + 8], image)
        ]
        assert found, f"image {i} is no crop of its padded image"
        offsets.add(found[0])
    assert len(offsets) > 1  # the images of a batch move independently
    # the same seed, the same shifts
    assert torch.equal(out, random_shift(x, pad, torch.Generator().manual_seed(5)))
    assert not torch.equal(out, random_shift(x, pad, torch.Generator().manual_seed(6)))
    assert random_shift(x, 0, torch.Generator()) is x


def test_only_training_batches_are_shifted():
    from fdl.stages.teacher import FlowModule

    module = FlowModule()
    module.cfg = types.SimpleNamespace(
        data=types.SimpleNamespace(augment_shift_px=2), run=types.SimpleNamespace(seed=0)
    )
    batch = {"images": images(), "state": torch.zeros(3, 10)}
    for training in (False, True):
        module._trainer = types.SimpleNamespace(training=training, global_step=4)
        out = module.on_after_batch_transfer(batch, 0)
        assert torch.equal(out["state"], batch["state"])
        assert torch.equal(out["images"], batch["images"]) != training
    again = module.on_after_batch_transfer(batch, 0)
    # drawn from the run seed and the global step
    assert torch.equal(again["images"], out["images"])


@pytest.mark.parametrize("decay, made", [(0.0, False), (0.99, True)])
def test_weight_averaging_is_on_exactly_when_a_decay_is_set(decay, made):
    callback = weight_averaging(types.SimpleNamespace(ema_decay=decay))
    assert (callback is not None) == made


def test_the_average_warms_up_then_decays_at_the_configured_rate():
    assert [warmed_up_decay(0.999, n) for n in (1, 11)] == [0.1, 0.55]
    assert warmed_up_decay(0.999, 100_000) == 0.999
    # a weight followed from 0 to 1 after ten updates at 0: the early zeros fade as the
    # warmed-up weights say, far faster than 0.999 ** updates
    model = torch.nn.Linear(1, 1, bias=False)
    averaged = torch.optim.swa_utils.AveragedModel(
        model, multi_avg_fn=partial(ema_update, decay=0.999)
    )
    with torch.no_grad():
        model.weight.zero_()
        for _ in range(10):
            averaged.update_parameters(model)
        model.weight.fill_(1.0)
        for _ in range(300):
            averaged.update_parameters(model)
    remaining = 1.0
    for n in range(11, 311):
        remaining *= warmed_up_decay(0.999, n)
    assert averaged.module.weight.item() == pytest.approx(1.0 - remaining, rel=1e-5)
    assert remaining < 0.04 < 0.999**300
