"""The correction student as an ONNX file, and onnxruntime running it under the fused
student's call contract.

    metadata = export_run("runs/stage3/usb_insertion-default-smoke-full", "student.onnx")
        # fdl export student
    student = OnnxStudent("student.onnx")            # onnxruntime on one intra-op thread
    student.check_matches(module.student, "CKPT")
        # ValueError unless the file was exported from these weights
    dF_hat, dD_hat = student(context, force, force_mask, state, reference, timing)

What the file holds. CorrectionStudent.forward, both passes of Phi (dF_hat and dD_hat) in one graph,
exported with torch.onnx's dynamo exporter: the module path traces into one clean graph, while the
fused inference path (fdl.models.student_inference) is the same function re-expressed with Python
branches on the batch size and TCN matrices built per history length, which is what an exporter must
not see. onnxruntime's own graph optimizations then fuse the module path's operators. The batch
dimension is dynamic; the prefix length N, the history length T and every feature width are fixed by
the run. Inputs `context` (B, N, d_E) float32, `context_mask` (B, N) bool, `force` (B, T, 6A)
float32, `force_mask` (B, T) bool, `state` (B, 10A), `reference` (B, K, 9A), `timing` (B, 2)
float32; outputs `d_force`, `d_delay` (B, K, 9A) float32 (d_delay zeros for student.heads = single,
as forward returns them).

Opset 18 (OPSET): onnxruntime has run it since 1.14, and it keeps scaled_dot_product_attention as
MatMul/Softmax. From opset 23 the exporter emits ONNX's Attention operator instead, whose CPU kernel
in onnxruntime 1.32 rejects the student's broadcast key mask (B, 1, 1, L) at run time.

More: docs/evaluation.md, "The exported student's contract".
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import json
import logging
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf
from torch import nn

from fdl import checkpoints
from fdl.deploy.inputs import WrenchHistory
from fdl.digests import verify, write_digest
from fdl.models.correction_student import CorrectionStudent, check_inputs, random_inputs
from fdl.models.force_encoders import check_history
from fdl.models.prefix import Prefix
from fdl.stages.student import load_student

OPSET = 18
# max |onnxruntime - fused path| accepted at export, in normalized pose coordinates
EXPORT_TOLERANCE = 1e-4
INPUTS = ("context", "context_mask", "force", "force_mask", "state", "reference", "timing")
OUTPUTS = ("d_force", "d_delay")
METADATA_KEY = "fdl"
FORMAT = "fdl.correction_student"
INSTALL = "pip install -e '.[onnx]'"


def require(name: str):
    """The optional module `name` (onnx, onnxruntime, onnxscript), or a ModuleNotFoundError
    naming the install."""
    try:
        return importlib.import_module(name)
    except ImportError:
        raise ModuleNotFoundError(
            f"the exported student needs {name}, in fdl's optional extra onnx: {INSTALL}"
        ) from None


def fingerprint(student: CorrectionStudent) -> str:
    """sha256 of a student's weights (names, dtypes, shapes and bytes of its
    state dict, in order)."""
    h = hashlib.sha256()
    for name, value in student.state_dict().items():
        h.update(f"{name}:{value.dtype}:{tuple(value.shape)};".encode())
        h.update(value.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


class _Graph(nn.Module):
    """CorrectionStudent.forward with the prefix as two tensors: what is exported."""

    def __init__(self, student: CorrectionStudent):
        super().__init__()
        self.student = student

    def forward(self, context, context_mask, force, force_mask, state, reference, timing):
        return self.student(
            Prefix(context, context_mask), force, force_mask, state, reference, timing
        )


@contextlib.contextmanager
def _quiet_exporter():
    """torch.onnx's warnings and log lines about what this graph does not use (torchvision's
    operators, pytree and axis-naming deprecations) silenced while it exports;
    errors still raise."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)


def _io(student: CorrectionStudent, n_context: int, history: int) -> tuple[dict, dict]:
    """{name: {"dtype", "shape"}} of the graph's inputs and outputs ("batch" marks the
    dynamic dimension)."""
    k, pose, f32 = student.k_steps, student.pose_dim, "float32"
    inputs = {
        "context": (f32, [n_context, student.d_prefix]),
        "context_mask": ("bool", [n_context]),
        "force": (f32, [history, student.wrench_dim]),
        "force_mask": ("bool", [history]),
        "state": (f32, [student.state_dim]),
        "reference": (f32, [k, pose]),
        "timing": (f32, [2]),
    }
    spec = lambda dtype, dims: {"dtype": dtype, "shape": ["batch", *dims]}  # noqa: E731
    return (
        {name: spec(*inputs[name]) for name in INPUTS},
        {name: spec(f32, [k, pose]) for name in OUTPUTS},
    )


def _tensors(
    context: Prefix, force, force_mask, state, reference, timing
) -> tuple[torch.Tensor, ...]:
    """The student's arguments as the graph's inputs, in INPUTS order."""
    return context.tokens, context.mask, force, force_mask, state, reference, timing


def _feeds(tensors: tuple[torch.Tensor, ...]) -> dict[str, np.ndarray]:
    return {name: x.detach().cpu().numpy() for name, x in zip(INPUTS, tensors, strict=True)}


def _max_abs_diff(a, b) -> float:
    return max(
        float(np.abs(np.asarray(x) - np.asarray(y)).max()) for x, y in zip(a, b, strict=True)
    )


def export_student(
    student: CorrectionStudent, path, n_context: int, history: int, provenance: dict | None = None
) -> dict:
    """Write `student` (eval mode, float32) to the ONNX file `path` atomically; returns
    the metadata it stores.

    n_context: the prefix length N the deployed teacher gives; history: the wrench history length T.
    The graph is checked with onnx.checker and run by onnxruntime on random inputs of those shapes
    (batch 1 and 2) against the fused inference path before it is written. `provenance` joins the
    metadata (the run's name, checkpoint, ...).
    """
    onnx, ort = require("onnx"), require("onnxruntime")
    require("onnxscript")
    student = student.eval()
    example = random_inputs(
        student, 2, n_context=n_context, history=history, generator=torch.Generator().manual_seed(0)
    )
    batch = torch.export.Dim("batch", min=1)
    with _quiet_exporter():
        program = torch.onnx.export(
            _Graph(student).eval(),
            _tensors(**example),
            dynamo=True,
            opset_version=OPSET,
            input_names=list(INPUTS),
            output_names=list(OUTPUTS),
            dynamic_shapes=tuple({0: batch} for _ in INPUTS),
            verbose=False,
        )
    proto = program.model_proto
    onnx.checker.check_model(proto)
    runtime = _runtime(ort, proto.SerializeToString(), threads=1)
    fused = student.compile_inference()
    diff = 0.0
    for inputs in (
        example,
        random_inputs(
            student,
            1,
            n_context=n_context,
            history=history,
            generator=torch.Generator().manual_seed(1),
        ),
    ):
        diff = max(
            diff,
            _max_abs_diff(runtime.run(list(OUTPUTS), _feeds(_tensors(**inputs))), fused(**inputs)),
        )
    if not diff <= EXPORT_TOLERANCE:
        raise RuntimeError(
            f"the exported graph differs from the fused student by {diff:.3g} > "
            f"{EXPORT_TOLERANCE:g}; not written"
        )
    inputs, outputs = _io(student, n_context, history)
    metadata = {
        "format": FORMAT,
        "version": 1,
        "opset": OPSET,
        "inputs": inputs,
        "outputs": outputs,
        "student": student.spec(),
        "weights_sha256": fingerprint(student),
        "max_abs_diff": diff,
        "torch": torch.__version__,
        "onnx": onnx.__version__,
        **(provenance or {}),
    }
    entry = proto.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, json.dumps(metadata, sort_keys=True)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        os.fchmod(fd, 0o644)  # an artefact to copy to the robot's computer, not a private file
        with os.fdopen(fd, "wb") as f:
            f.write(proto.SerializeToString())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    write_digest(path)
    return metadata


def stage3_checkpoint(run_dir, which: str = "last") -> Path:
    """The `which` checkpoint of a FINISHED stage-3 run directory; an error naming what
    the directory lacks."""
    run = Path(run_dir)
    hint = (
        "pass a finished stage-3 run directory, runs/stage3/<task>-<task "
        "variant>-<profile>-<method>"
    )
    if not run.is_dir():
        raise FileNotFoundError(f"{run} is not a directory: {hint}")
    ckpt = run / "checkpoints" / f"{which}.ckpt"
    if not (run / "config.yaml").is_file() or not ckpt.is_file():
        raise FileNotFoundError(
            f"{run} is not a run directory with a {which} checkpoint (no config.yaml or "
            f"checkpoints/{which}.ckpt): {hint}"
        )
    stage = int(checkpoints.load(ckpt).get("fdl_stage", 1))
    if stage != 3:
        raise ValueError(f"{run} is a stage-{stage} run: the student is trained by stage 3; {hint}")
    if not (run / "metrics.json").is_file():
        raise ValueError(
            f"{run} is not finished (no metrics.json): finish it with `fdl train stage3 ...` (a "
            "rerun resumes it), then export"
        )
    return ckpt


def export_run(run_dir, path, which: str = "last") -> dict:
    """`fdl export student RUN --onnx PATH`: the student of a finished stage-3 run, with
    the run's shapes."""
    ckpt = stage3_checkpoint(run_dir, which)
    run = Path(run_dir)
    module = load_student(str(ckpt))
    cfg = OmegaConf.load(run / "config.yaml")
    n_context = len(cfg.data.cameras) * int(cfg.model.vision_tokens) + int(
        cfg.model.max_instruction_tokens
    )
    history = WrenchHistory(
        float(cfg.data.force_history_s), float(cfg.data.control_hz), module.student.n_arms
    ).length
    provenance = {
        "run": run.resolve().name,
        "checkpoint": which,
        "config_sha256": hashlib.sha256((run / "config.yaml").read_bytes()).hexdigest(),
    }
    return export_student(module.student, path, n_context, history, provenance)


def _runtime(ort, model, threads: int):
    """onnxruntime's CPU inference on `model` (a path or the serialized bytes), `threads`
    intra-op threads."""
    options = ort.SessionOptions()
    options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])


class OnnxStudent:
    """onnxruntime on an exported student, called like FusedStudent: torch tensors in,
    (dF_hat, dD_hat) out.

    threads: onnxruntime's intra-op threads (default 1, like deployment's one torch thread)."""

    def __init__(self, path, threads: int = 1):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(
                f"no exported student at {self.path}: write it with `fdl export student RUN "
                f"--onnx {self.path}`"
            )
        ort = require("onnxruntime")
        verify(self.path, f"export it again with `fdl export student RUN --onnx {self.path}`")
        self.runtime = _runtime(ort, str(self.path), threads)
        raw = self.runtime.get_modelmeta().custom_metadata_map.get(METADATA_KEY)
        metadata = json.loads(raw) if raw else {}
        if metadata.get("format") != FORMAT:
            raise ValueError(
                f"{self.path} is not a student written by `fdl export student` (no "
                f"{METADATA_KEY!r} metadata): export it again"
            )
        self.metadata = metadata
        shapes = {name: spec["shape"][1:] for name, spec in metadata["inputs"].items()}
        self.n_context, self.d_prefix = shapes["context"]
        self.history, self.wrench_dim = shapes["force"]
        self.state_dim = shapes["state"][0]
        self.k_steps, self.pose_dim = shapes["reference"]

    def check_matches(self, student: CorrectionStudent, source: str) -> None:
        """Raise ValueError unless this file was exported from `student`'s weights
        (`source`: where they are)."""
        if fingerprint(student) != self.metadata["weights_sha256"]:
            m = self.metadata
            raise ValueError(
                f"{self.path} was exported from another student (run {m.get('run')}, checkpoint "
                f"{m.get('checkpoint')}) than the one deployed ({source}): export that run again "
                f"with `fdl export student RUN --onnx {self.path}`"
            )

    def _run(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        return self.runtime.run(list(OUTPUTS), feeds)

    def __call__(
        self,
        context: Prefix,
        force: torch.Tensor,
        force_mask: torch.Tensor,
        state: torch.Tensor,
        reference: torch.Tensor,
        timing: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """FusedStudent's contract: -> (dF_hat, dD_hat), each (B, K, 9A) float32."""
        check_inputs(
            context,
            force,
            state,
            reference,
            timing,
            self.state_dim,
            self.k_steps,
            self.pose_dim,
            self.d_prefix,
        )
        check_history(force, force_mask, self.wrench_dim)
        if context.tokens.shape[1] != self.n_context or force.shape[1] != self.history:
            raise ValueError(
                f"{self.path} takes {self.n_context} prefix tokens and a wrench history of "
                f"{self.history} steps, got {context.tokens.shape[1]} and {force.shape[1]}: "
                "export the student of the run that is deployed"
            )
        tensors = _tensors(context, force, force_mask, state, reference, timing)
        for name, x in zip(INPUTS, tensors, strict=True):
            if str(x.dtype).removeprefix("torch.") != self.metadata["inputs"][name]["dtype"]:
                raise ValueError(
                    f"student input {name} must be {self.metadata['inputs'][name]['dtype']}, got "
                    f"{x.dtype}"
                )
        out = self._run(_feeds(tensors))
        return torch.from_numpy(out[0]), torch.from_numpy(out[1])
