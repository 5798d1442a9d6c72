"""Batch-invariant inference (fdl.models.rowwise): with rowwise=True every row of a batch gets bit for bit its batch-1
result, whatever the batch width, the row's slot and the other rows; rowwise=False is the unchanged batched path."""

import pytest
import torch

from fdl.config import compose
from fdl.models.language import InstructionTokenizer
from fdl.models.prefix import Prefix
from fdl.models.rowwise import addmm_rows, per_row
from fdl.models.student import random_inputs
from fdl.models.teacher import TemporalTeacher, random_batch
from fdl.stages.stage3 import StudentModule

INSTRUCTION = "insert the usb plug into the port"
ROWS = 16


def _teacher(cfg, force_encoder="tcn"):
    torch.manual_seed(0)
    vocab = InstructionTokenizer.from_instructions([INSTRUCTION]).vocab
    cfg = compose(["smoke"] if cfg == "smoke" else [cfg], [f"model.force_encoder={force_encoder}"])
    teacher = TemporalTeacher.from_config(cfg, vocab, n_arms=1, n_cameras=len(cfg.data.cameras)).eval()
    torch.nn.init.normal_(teacher.adapter.w_out.weight, std=0.1)  # a trained adapter is not the identity
    batch = random_batch(teacher, ROWS, image_size=cfg.data.image_size, generator=torch.Generator().manual_seed(1))
    teacher.normalizer.fit(batch["state"], batch["actions"].flatten(0, 1), batch["force"].flatten(0, 1))
    return cfg, teacher, batch


def _slots(width: int) -> list[list[int]]:
    """Row sets of this width: the first rows, the last rows and a scattered, reversed choice."""
    return [list(range(width)), list(range(ROWS - width, ROWS)), list(range(ROWS - 1, -1, -2))[:width]]


def test_per_row_is_the_call_itself_at_batch_1():
    x = torch.randn(1, 5)
    calls = []
    assert per_row(lambda t: calls.append(t) or t * 2, x).equal(x * 2) and calls[0] is x


def test_addmm_rows_gives_every_row_its_batch_1_product(one_torch_thread):
    g = torch.Generator().manual_seed(4)
    for k, n in ((352, 192), (96, 32), (40, 64)):
        weight, bias = torch.randn(k, n, generator=g), torch.randn(n, generator=g)
        x = torch.randn(ROWS, 2 * k, generator=g)[:, ::2]  # a strided view, as the student slices its streams
        row_bias = torch.randn(ROWS, n, generator=g)
        alone = [torch.addmm(bias, x[i:i + 1], weight) for i in range(ROWS)]
        alone_row_bias = [torch.addmm(row_bias[i:i + 1], x[i:i + 1], weight) for i in range(ROWS)]
        for width in (2, 3, 16):
            for rows in _slots(width):
                idx = torch.tensor(rows)
                for got, want in ((addmm_rows(bias, x[idx], weight), alone),
                                  (addmm_rows(row_bias[idx], x[idx], weight), alone_row_bias)):
                    assert all(torch.equal(got[j:j + 1], want[i]) for j, i in enumerate(rows)), (k, n, rows)
    assert addmm_rows(bias, x[:1], weight).equal(torch.addmm(bias, x[:1], weight))


@pytest.mark.parametrize(("profile", "force_encoder"), [("smoke", "tcn"), ("smoke", "instant"), ("smoke", "none"),
                                                        ("small", "tcn")])
def test_teacher_rows_are_their_batch_1_results(one_torch_thread, profile, force_encoder):
    cfg, teacher, batch = _teacher(profile, force_encoder)
    eps = torch.randn(ROWS, teacher.horizon, teacher.action_dim, generator=torch.Generator().manual_seed(2))
    tokens, token_mask = teacher.encode_instructions([INSTRUCTION] * ROWS)
    images, state, force = batch["images"], batch["state"], (batch["force"], batch["force_mask"])
    with torch.inference_mode():
        prefixes = [teacher.encode_prefix(images[i:i + 1], tokens[i:i + 1], token_mask[i:i + 1]) for i in range(ROWS)]
        alone = {mode: [teacher.sample(prefixes[i], state[i:i + 1], None if mode == "agnostic" else
                                       (force[0][i:i + 1], force[1][i:i + 1]), eps[i:i + 1], mode)
                        for i in range(ROWS)] for mode in ("agnostic", "conditioned")}
        widths = (2, 3, 5, 16) if profile == "smoke" else (2, 16)
        for width in widths:
            for rows in _slots(width):
                idx = torch.tensor(rows)
                prefix = teacher.encode_prefix(images[idx], tokens[idx], token_mask[idx])
                for j, i in enumerate(rows):
                    assert torch.equal(prefix.tokens[j:j + 1], prefixes[i].tokens), (width, rows, i)
                for mode, chunks in alone.items():
                    history = None if mode == "agnostic" else (force[0][idx], force[1][idx])
                    out = teacher.sample(prefix, state[idx], history, eps[idx], mode, rowwise=True)
                    for j, i in enumerate(rows):
                        assert torch.equal(out[j:j + 1], chunks[i]), (mode, width, rows, i)


@pytest.mark.parametrize(("profile", "heads", "history"), [("smoke", "separate", 11), ("smoke", "single", 11),
                                                           ("small", "separate", 11), ("small", "separate", 3)])
def test_student_rows_are_their_batch_1_results(one_torch_thread, profile, heads, history):
    """history 3: the TCN's middle layer (dilation 2) feeds one step per sample, a one-row product too."""
    cfg = compose([profile], [f"student.heads={heads}"])
    _, teacher, _ = _teacher(profile)
    student = StudentModule(cfg, n_arms=1, d_prefix=cfg.model.d_model,
                            normalizer_state=teacher.normalizer.state_dict()).eval()
    for p in student.parameters():  # larger weights than the initialisation: every head and token matters
        if p.ndim > 1:
            torch.nn.init.normal_(p, std=0.2)
    fused = student.student.compile_inference()
    inputs = random_inputs(student.student, ROWS, n_context=40, history=history,
                           generator=torch.Generator().manual_seed(3))

    def take(idx):
        return {k: Prefix(v.tokens[idx], v.mask[idx]) if isinstance(v, Prefix) else v[idx] for k, v in inputs.items()}

    with torch.inference_mode():
        alone = [fused(**take(slice(i, i + 1))) for i in range(ROWS)]
        for width in (2, 3, 5, 16):
            for rows in _slots(width):
                d_force, d_delay = fused(**take(torch.tensor(rows)), rowwise=True)
                for j, i in enumerate(rows):
                    assert torch.equal(d_force[j:j + 1], alone[i][0]) and torch.equal(d_delay[j:j + 1], alone[i][1]), \
                        (width, rows, i)
