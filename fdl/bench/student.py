"""Correction-student speed on one CPU thread (docs/architecture.md sec. 9), with the teacher
reference and extraction.

Everything uses the small profile (configs/profiles/small.yaml composed with fdl.config.compose),
random weights and random inputs in the batch contract (fdl.models.temporal_teacher.random_batch):
  student      CorrectionStudent(cfg.student, n_arms, d_prefix = model.d_model) at batch 1, its
               fused inference path (compile_inference, as deployed) under torch.inference_mode:
               both passes of Phi in one call, on a small-teacher prefix (cameras x
               model.vision_tokens + model.max_instruction_tokens tokens) and a wrench history of
               data.force_history_s * data.control_hz + 1 steps. Median wall time over `passes`
               (>= 1000) after `warmup_passes`; also p90 and the median under torch.no_grad.
  onnx         the student exported to ONNX (fdl.deploy.onnx_student, opset 18), run by onnxruntime
               on one intra-op thread through OnnxStudent as with deploy.student_backend=onnx (torch
               tensors in and out, inputs checked): median and p90 of as many passes on the same
               inputs, in blocks of 100 alternating with the fused path's (shared-machine load hits
               both alike); onnx_max_abs_diff = max |onnxruntime - fused| over both outputs.
  reference    TemporalTeacher at batch 1 in eval mode under torch.inference_mode: encode_prefix +
               flow.sample_steps Euler steps of `sample` in mode agnostic (fdl.bench.teacher uses
               no_grad); median over `reference_passes` (>= 50). ratio = reference / student median.
  extraction   fdl.targets.extract's teacher work for `samples` correction samples sharing `queries`
               reference queries: per query one encode_prefix and one agnostic sample (A_k^ref),
               then cond + ref of every sample by TemporalTeacher.sample_pair in chunks of
               targets.batch_size, from the query prefixes (prefix.take, extract.py's reuse) or
               recomputing the prefix per sample (encode_prefix on its query frame). samples/s =
               samples / median wall time over `extraction_repeats` (interleaved); speedup =
               recompute / reuse time, about 1 + (prefix of every sample) / (whole extraction):
               sample_pair's 2B-row Euler sampling dominates both.

More: BENCHMARKS.md, "How `fdl bench student` measures".
"""

from __future__ import annotations

import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch

from fdl.bench.teacher import INSTRUCTION
from fdl.config import compose
from fdl.config.schema import StudentConfig
from fdl.deploy.onnx_student import OPSET, OnnxStudent, export_student, require
from fdl.models.correction_student import CorrectionStudent, count_parameters, random_inputs
from fdl.models.language import InstructionTokenizer
from fdl.models.temporal_teacher import TemporalTeacher, random_batch

N_ARMS = 1  # the default task (usb_insertion) has one arm


def _ms(seconds: list[float], q: float = 0.5) -> float:
    """The q-quantile of wall times, in milliseconds."""
    if q == 0.5:
        return 1000.0 * statistics.median(seconds)
    return 1000.0 * statistics.quantiles(seconds, n=100)[int(round(100 * q)) - 1]


def _timed(fn, warmup: int, passes: int) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(passes):
        start = time.perf_counter()
        fn()
        out.append(time.perf_counter() - start)
    return out


def _timed_together(fns: list, warmup: int, passes: int, block: int = 100) -> list[list[float]]:
    """_timed of each function, their passes run in alternating blocks, so that load changes hit
    all of them alike."""
    for fn in fns:
        _timed(fn, warmup, 0)
    out = [[] for _ in fns]
    for start in range(0, passes, block):
        for fn, seconds in zip(fns, out, strict=True):
            seconds += _timed(fn, 0, min(block, passes - start))
    return out


def _teacher(cfg):
    vocab = InstructionTokenizer.from_instructions([INSTRUCTION]).vocab
    return TemporalTeacher.from_config(
        cfg, vocab, n_arms=N_ARMS, n_cameras=len(cfg.data.cameras)
    ).eval()


def _student_figures(cfg, teacher, history: int, warmup: int, passes: int) -> dict:
    student = CorrectionStudent(
        StudentConfig.from_mapping(cfg.student), N_ARMS, int(cfg.model.d_model)
    ).eval()
    g = torch.Generator().manual_seed(1)
    batch = random_batch(
        teacher, 1, image_size=int(cfg.data.image_size), history=history, generator=g
    )
    with torch.inference_mode():
        context = teacher.encode_prefix(batch["images"], batch["tokens"], batch["token_mask"])
    inputs = random_inputs(
        student, 1, n_context=context.tokens.shape[1], history=history, generator=g
    )
    inputs.update(
        context=context, force=batch["force"], force_mask=batch["force_mask"], state=batch["state"]
    )
    fused = student.compile_inference()  # the path deployment runs
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "student.onnx"
        export_student(student, path, n_context=int(context.tokens.shape[1]), history=history)
        exported = OnnxStudent(path, threads=1)  # what deploy.student_backend=onnx runs
        with torch.inference_mode():
            seconds, onnx_seconds = _timed_together(
                [lambda: fused(**inputs), lambda: exported(**inputs)], warmup, passes
            )
            d_f, d_d = fused(**inputs)
            onnx_diff = max(
                float((a - b).abs().max())
                for a, b in zip(exported(**inputs), (d_f, d_d), strict=True)
            )
    with torch.no_grad():
        no_grad = _timed(lambda: fused(**inputs), warmup, passes)
    if not (bool(torch.isfinite(d_f).all()) and bool(torch.isfinite(d_d).all())):
        raise RuntimeError("the student's corrections are not finite")
    return {
        "d_model": student.d_model,
        "d_prefix": student.d_prefix,
        "prefix_tokens": int(context.tokens.shape[1]),
        "history_steps": history,
        "K": student.k_steps,
        "heads": student.config.heads,
        "parameters": count_parameters(student),
        "passes": len(seconds),
        "ms_median": _ms(seconds),
        "ms_p10": _ms(seconds, 0.1),
        "ms_p90": _ms(seconds, 0.9),
        "no_grad_ms_median": _ms(no_grad),
        "onnx_ms_median": _ms(onnx_seconds),
        "onnx_ms_p90": _ms(onnx_seconds, 0.9),
        "onnx_max_abs_diff": onnx_diff,
        "onnx_opset": OPSET,
        "onnxruntime": require("onnxruntime").__version__,
    }


def _reference_seconds(cfg, teacher, history: int, warmup: int, passes: int) -> list[float]:
    batch = random_batch(
        teacher,
        1,
        image_size=int(cfg.data.image_size),
        history=history,
        generator=torch.Generator().manual_seed(0),
    )
    eps = torch.randn(
        1, teacher.horizon, teacher.action_dim, generator=torch.Generator().manual_seed(0)
    )

    def reference():
        prefix = teacher.encode_prefix(batch["images"], batch["tokens"], batch["token_mask"])
        return teacher.sample(prefix, batch["state"], None, eps, "agnostic")

    with torch.inference_mode():
        seconds = _timed(reference, warmup, passes)
        if not bool(torch.isfinite(reference()).all()):
            raise RuntimeError("the reference chunk is not finite")
    return seconds


def _extraction(cfg, teacher, history: int, queries: int, samples: int, repeats: int) -> dict:
    """Wall seconds of the extraction's teacher work with the prefix reused per query vs
    recomputed per sample."""
    size, chunk = int(cfg.data.image_size), int(cfg.targets.batch_size)
    g = torch.Generator().manual_seed(2)
    query = random_batch(teacher, queries, image_size=size, history=history, generator=g)
    corr = random_batch(teacher, samples, image_size=size, history=history, generator=g)
    # the query selected by each correction sample (sorted in time)
    k = torch.arange(samples) * queries // samples
    eps = torch.randn(queries, teacher.horizon, teacher.action_dim, generator=g)
    chunks = torch.arange(samples).split(chunk)

    def run(reuse: bool) -> float:
        """One pass over the samples; returns the seconds spent on the correction
        samples' prefixes."""
        prefix = teacher.encode_prefix(query["images"], query["tokens"], query["token_mask"])
        teacher.sample(prefix, query["state"], None, eps, "agnostic")  # A_k^ref
        prefix_s = 0.0
        for index in chunks:
            kc = k[index]
            start = time.perf_counter()
            if reuse:
                p = prefix.take(kc)
            else:
                p = teacher.encode_prefix(
                    query["images"][kc], query["tokens"][kc], query["token_mask"][kc]
                )
            prefix_s += time.perf_counter() - start
            cond, ref = teacher.sample_pair(
                p, corr["state"][index], (corr["force"][index], corr["force_mask"][index]), eps[kc]
            )
        if not (bool(torch.isfinite(cond).all()) and bool(torch.isfinite(ref).all())):
            raise RuntimeError("the paired chunks are not finite")
        return prefix_s

    seconds = {True: [], False: []}
    prefix_seconds = {True: [], False: []}
    with torch.inference_mode():
        for reuse in (True, False):  # warm-up
            run(reuse)
        for _ in range(repeats):
            for reuse in (True, False):  # interleaved, so that load changes hit both alike
                start = time.perf_counter()
                prefix_seconds[reuse].append(run(reuse))
                seconds[reuse].append(time.perf_counter() - start)
    reuse_s, recompute_s = statistics.median(seconds[True]), statistics.median(seconds[False])
    return {
        "queries": queries,
        "samples": samples,
        "chunk": chunk,
        "repeats": repeats,
        "reuse_s_median": reuse_s,
        "recompute_s_median": recompute_s,
        "sample_prefixes_reuse_s_median": statistics.median(prefix_seconds[True]),  # prefix.take
        "sample_prefixes_recompute_s_median": statistics.median(
            prefix_seconds[False]
        ),  # encode_prefix
        "samples_per_s": samples / reuse_s,
        "recompute_samples_per_s": samples / recompute_s,
        "speedup": recompute_s / reuse_s,
    }


def measure(
    warmup_passes: int = 200,
    passes: int = 2000,
    reference_warmup: int = 5,
    reference_passes: int = 50,
    queries: int = 4,
    samples: int = 64,
    extraction_repeats: int = 5,
    **_,
) -> dict:
    """Student, reference and extraction figures of the small profile; the
    headline keys at top level.

    Other keyword arguments of `fdl bench` (episodes, tasks) do not apply and are ignored.
    """
    if (
        passes < 1000
        or reference_passes < 50
        or extraction_repeats < 1
        or not 1 <= queries <= samples
    ):
        raise ValueError(
            f"need passes >= 1000, reference_passes >= 50, extraction_repeats >= 1 and "
            f"1 <= queries <= samples, got {passes}, {reference_passes}, {extraction_repeats}, "
            f"{queries}, {samples}"
        )
    threads, rng = torch.get_num_threads(), torch.get_rng_state()
    load_start = os.getloadavg()[0]
    torch.set_num_threads(1)
    try:
        torch.manual_seed(0)
        cfg = compose(["small"])
        history = int(round(float(cfg.data.force_history_s) * float(cfg.data.control_hz))) + 1
        teacher = _teacher(cfg)
        student = _student_figures(cfg, teacher, history, warmup_passes, passes)
        reference_s = _reference_seconds(cfg, teacher, history, reference_warmup, reference_passes)
        extraction = _extraction(cfg, teacher, history, queries, samples, extraction_repeats)
    finally:
        torch.set_num_threads(threads)
        torch.set_rng_state(rng)
    reference = {
        "passes": len(reference_s),
        "sample_steps": int(cfg.flow.sample_steps),
        "d_model": int(cfg.model.d_model),
        "ms_median": _ms(reference_s),
        "ms_p90": _ms(reference_s, 0.9),
    }
    return {
        "profile": "small",
        "student": student,
        "reference": reference,
        "extraction": extraction,
        "torch": torch.__version__,
        "load_average_1min_start": load_start,
        "student_ms_median": student["ms_median"],
        "onnx_ms_median": student["onnx_ms_median"],
        "onnx_max_abs_diff": student["onnx_max_abs_diff"],
        "reference_ms_median": reference["ms_median"],
        "ratio": reference["ms_median"] / student["ms_median"],
        "extraction_samples_per_s": extraction["samples_per_s"],
        "extraction_speedup": extraction["speedup"],
        "machine": (
            f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, one used"
        ),
        "threads": 1,
        "load_average_1min": os.getloadavg()[
            0
        ],  # other processes on the machine make the figures noisier
    }
