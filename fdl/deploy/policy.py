"""A deployed method: how teacher queries produce references and whether (and on what) a
student corrects them.

    spec = PolicySpec(method, teacher_ckpt, student_ckpt, reference_mode, executor, cameras, ...)
        # picklable
    policy = build_policy(spec)              # loads the checkpoints (CPU, eval mode)
    policy.reference(t, obs, instruction, history, eps) -> Reference;
    policy.correct(query, obs, history)
    policy.reference_batch(replicas, queries), policy.correct_batch(replicas, queries)
        # one call for many envs
    policy.place_teacher("cuda")      # the teacher's networks on an accelerator (a policy server's)

Which checkpoints a method deploys is decided above this layer (fdl.evaluate.specs, from the run
directories); a policy only executes them. reference_mode and student_input take the values of the
methods table (fdl.methods): the teacher in its agnostic mode, on a measured-zero wrench, or
conditioned on the wrench history (direct execution; no_force_vla-like teachers have no force
input); the student on the episode's own wrench history, a measured zero (mask True) or another
episode's real history (fdl.deploy.wrench_bank). The student runs its fused inference path
(CorrectionStudent.compile_inference), built once when the policy is, or, where the spec names an
exported student (deploy.student_backend=onnx, deploy.student_onnx), onnxruntime on that file
(fdl.deploy.onnx_student.OnnxStudent, checked to hold the checkpoint's weights); the rest of the
policy (normalizer, trained cache ages) still comes from the checkpoint. The student's trained
cache-age range (recorded in its checkpoint) bounds the executor: an ExecutorConfig left unbounded
(trained_max_age_s = inf) gets the student's max, so deploy.stale_reference acts beyond it (a max of
0, a student trained on fresh references only, leaves it unbounded). How queries become chunks is
the policy's `sampler` (fdl.deploy.chunk_sampler: the plain one, or a method's own, e.g.
fdl.methods.rtc's guidance or fdl.methods.implicit_rdp's re-generation, whose `regenerate_batch` the
loop calls between queries). A network whose force input is a chunk's wrench stream exposes `stream`
(fdl.conventions.timing.ChunkForceStream), and the policy's history is then that long.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, replace

import numpy as np
import torch

from fdl.conventions.normalizer import Normalizer, measured_zero_history
from fdl.deploy.chunk_sampler import ChunkSampler
from fdl.deploy.executor import Executor, ExecutorConfig, StudentQuery
from fdl.deploy.inputs import (
    WrenchHistory,
    force_history,
    image_batch,
    stack_rows,
    state_pose,
    state_vector,
    wrench_input_max,
)
from fdl.deploy.onnx_student import OnnxStudent
from fdl.deploy.reference import Reference
from fdl.deploy.wrench_bank import WrenchBank
from fdl.methods import REFERENCE_MODES, STUDENT_INPUTS
from fdl.models.prefix import Prefix
from fdl.stages.agnostic import load_teacher
from fdl.stages.student import load_student


class Policy:
    """One evaluated method: how teacher queries produce references and whether a student corrects
    them.

    reset(seed)                                   a new episode (the trial seed picks the donor)
    reference(t, obs, history, eps) -> Reference  the teacher query at frame tick t; eps (1, H, Da)
    correct(query, obs, history) -> (dF, dD)      a student query (only when `uses_student`)
    replica() -> Policy                           the networks shared, its own episode state (one
                                                  per env of a lockstep batch)
    reference_batch / correct_batch               several replicas' queries in one network call
    input_max                                     {"student", "teacher"}: this episode's
                                                  wrench_input_max per network (float | None)

    `executor` composes the commands (fdl.deploy.executor); `direct` marks the direct-chunk
    baselines; `student_inference` runs the student (its fused path, or the OnnxStudent
    build_policy passes in); `device` is where the teacher's networks run (place_teacher), all else
    runs on the host CPU; student_input: measured (the episode's own history) | zeroed (a measured
    zero) | shuffled (from `wrench_bank`).
    """

    def __init__(
        self,
        name: str,
        teacher,
        executor_config: ExecutorConfig,
        reference_mode: str,
        cameras,
        image_size: int,
        history_s: float,
        control_hz: float,
        student=None,
        student_input: str = "measured",
        wrench_bank: WrenchBank | None = None,
        student_inference=None,
        sampler: ChunkSampler | None = None,
    ):
        if reference_mode not in REFERENCE_MODES:
            raise ValueError(
                f"reference_mode must be one of {REFERENCE_MODES}, got {reference_mode!r}"
            )
        if student_input not in STUDENT_INPUTS:
            raise ValueError(
                f"student_input must be one of {STUDENT_INPUTS}, got {student_input!r}"
            )
        if (student_input == "shuffled") != (wrench_bank is not None):
            raise ValueError("student_input=shuffled needs a wrench_bank, and only it uses one")
        self.name, self.teacher, self.student = name, teacher, student
        self.reference_mode, self.student_input, self.wrench_bank = (
            reference_mode,
            student_input,
            wrench_bank,
        )
        self.cameras, self.image_size = tuple(cameras), int(image_size)
        self.history_s, self.control_hz = float(history_s), float(control_hz)
        self.n_arms = int(teacher.n_arms)
        self.normalizer: Normalizer = teacher.normalizer
        if student is not None:
            if teacher.force_signal != "wrench":
                raise ValueError(
                    f"method {name!r}: the student reads the wrench history, its teacher "
                    f"conditions on {teacher.force_signal}; a joint-torque teacher (ta_vla) is "
                    "executed directly"
                )
            _check_same_normalizer(teacher.normalizer, student.normalizer)
            if student.student.k_steps != executor_config.k_steps:
                raise ValueError(
                    f"the student predicts K={student.student.k_steps} steps, the executor "
                    f"composes K={executor_config.k_steps}"
                )
        if student_inference is not None and student is None:
            raise ValueError("a student_inference runs a student: give its checkpoint's module too")
        # what correct() runs: the fused path, or the exported student's runtime (same contract)
        if student_inference is None and student is not None:
            student_inference = student.student.compile_inference()
        self.student_inference = student_inference
        trained = None if student is None else student.cache_age
        # A student trained on fresh references only (every cache age 0: no_schedule_replay) has no
        # range to bound it: it is executed at every age, as that ablation means, instead of every
        # query counting as beyond it.
        if (
            trained is not None
            and trained["max"] > 0
            and math.isinf(executor_config.trained_max_age_s)
        ):
            executor_config = replace(executor_config, trained_max_age_s=float(trained["max"]))
        self.executor = Executor(executor_config, self.normalizer, self.n_arms)
        if self.uses_student and student is None:
            raise ValueError(f"method {name!r} executes student corrections: it needs a student")
        self.direct = executor_config.direct_chunks
        # a network whose force input is a chunk's wrench stream
        self.stream = getattr(teacher, "stream", None)
        self.sampler = ChunkSampler() if sampler is None else sampler
        self.sampler.check(self)
        self.device = torch.device("cpu")
        self._instruction: tuple[str, tuple[torch.Tensor, torch.Tensor]] | None = None
        self.reset()

    def place_teacher(self, device: str) -> None:
        """Run the teacher's networks on `device` (e.g. cuda on a policy server's GPU). Queries are
        still prepared on the host and references come back to it: the normalizer (a host copy), the
        executor and the student stay on the CPU, and on the CPU itself nothing changes."""
        device = usable_device(device)
        if device == self.device:
            return
        host = copy.deepcopy(self.normalizer)  # the teacher's own moves with it
        self.teacher.to(device)
        self.normalizer = host
        self.executor = Executor(self.executor.config, host, self.n_arms)
        self.device, self._instruction = device, None

    @property
    def uses_student(self) -> bool:
        return self.executor.uses_student

    @property
    def horizon(self) -> int:
        return int(self.teacher.horizon)

    @property
    def action_dim(self) -> int:
        return int(self.teacher.action_dim)

    def history(self) -> WrenchHistory:
        """The live force samples the networks read: the teacher's signal (the wrench; TA-VLA: the
        external joint torques) over T_F, or for a network that reads a chunk's wrench stream
        (`stream`) that whole stream."""
        if self.stream is not None:
            return WrenchHistory(self.stream.window_s, self.control_hz, self.n_arms)
        return force_history(
            self.teacher.force_signal, self.history_s, self.control_hz, self.n_arms
        )

    def force_input(self, t: float, history: WrenchHistory) -> tuple[torch.Tensor, torch.Tensor]:
        """The normalized teacher force input of a chunk queried at t: its history, or a network's
        chunk stream (whose not yet measured part holds the latest sample), the
        input audit recorded."""
        lead = 0.0 if self.stream is None else self.stream.lead_s
        return self._audit("teacher", *history.normalized(t + lead, self.normalizer))

    def reset(self, seed: int | None = None) -> None:
        """A new episode (of the trial with this seed): forget references, queries
        and the input audit."""
        self.executor.reset()
        self.input_max: dict[str, float | None] = {"student": None, "teacher": None}
        self._replay = (
            None if self.wrench_bank is None or seed is None else self.wrench_bank.replay(seed)
        )
        self.sampler_state = None  # what the sampler keeps of this episode (ChunkSampler.keep)

    def _audit(
        self, network: str, force: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Record what `network` receives (batch 1; wrench_input_max) and pass the input through."""
        self._record_input_max(network, wrench_input_max(self.normalizer, force, mask)[0])
        return force, mask

    def _record_input_max(self, network: str, value: float) -> None:
        seen = self.input_max[network]
        self.input_max[network] = value if seen is None else max(seen, value)

    def _tokens(self, instruction: str) -> tuple[torch.Tensor, torch.Tensor]:
        if self._instruction is None or self._instruction[0] != instruction:
            self._instruction = (instruction, self.teacher.encode_instructions([instruction]))
        return self._instruction[1]

    def replica(self) -> Policy:
        """A policy that shares this one's networks and keeps its own episode state (executor, input
        audit, donor): one per environment of a lockstep batch (fdl.deploy.loop.run_episodes)."""
        twin = copy.copy(self)
        twin.executor = Executor(self.executor.config, self.normalizer, self.n_arms)
        twin.reset()
        return twin

    def reference(
        self, t: float, obs: dict, instruction: str, history: WrenchHistory, eps: torch.Tensor
    ) -> Reference:
        """The teacher query started at frame tick t: its chunk relative to S_k = the state at t."""
        return self.reference_batch([self], [(t, obs, instruction, history, eps)])[0]

    def correct(
        self, query: StudentQuery, obs: dict, history: WrenchHistory
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(dF_hat, dD_hat) (1, K, 9A) for a student query started at query.start_time
        (= the current tick)."""
        return self.correct_batch([self], [(query, obs, history)])[0]

    def _teacher_inputs(self, t: float, obs: dict, instruction: str, history: WrenchHistory):
        """One teacher query's (images, tokens, token mask, normalized state, force
        history | None), batch 1."""
        tokens, token_mask = self._tokens(instruction)
        images = image_batch(obs, self.cameras, self.image_size)
        state = self.normalizer.normalize_states(state_vector(obs))
        force = None
        if self.reference_mode == "zero_wrench":
            force = self._audit(
                "teacher", *measured_zero_history(self.normalizer, 1, history.length)
            )
        elif self.reference_mode != "agnostic" and self.teacher.force_encoder is not None:
            # direct execution of the force-conditioned teacher (no_force_vla:
            # no force input at all)
            force = self.force_input(t, history)
        return images, tokens, token_mask, state, force

    @torch.no_grad()
    def reference_batch(self, policies: list[Policy], queries: list[tuple]) -> list[Reference]:
        """The teacher queries (t, obs, instruction, history, eps) of `policies` (replicas of this
        policy, one per query) in one network call; each reference is the one its policy's
        `reference` gives alone up to float rounding (the kernels a batch gets are not the batch-1
        ones: docs/reproducibility.md)."""
        teacher = self.teacher
        inputs = [
            p._teacher_inputs(t, obs, instruction, history)
            for p, (t, obs, instruction, history, _) in zip(policies, queries, strict=True)
        ]
        on = self.device
        images, tokens, token_mask, state = (
            stack_rows([x[i] for x in inputs]).to(on) for i in range(4)
        )
        eps = stack_rows([q[4] for q in queries]).to(on)
        prefix = teacher.encode_prefix(images, tokens, token_mask)
        force = (
            None
            if inputs[0][4] is None
            else tuple(stack_rows([x[4][i] for x in inputs]).to(on) for i in range(2))
        )
        mode = "agnostic" if self.reference_mode == "agnostic" else "conditioned"
        chunks = self.sampler.sample(self, policies, queries, prefix, state, force, eps, mode)
        chunks, host = chunks.cpu(), Prefix(prefix.tokens.cpu(), prefix.mask.cpu())
        out = []
        for i, (p, (t, obs, _, _, _)) in enumerate(zip(policies, queries, strict=True)):
            pos, rot = state_pose(obs)
            self.sampler.keep(
                p,
                Prefix(prefix.tokens[i : i + 1], prefix.mask[i : i + 1]),
                state[i : i + 1],
                eps[i : i + 1],
                float(t),
                pos,
                rot,
            )
            student_row = (
                Prefix(host.tokens[i : i + 1], host.mask[i : i + 1]) if self.uses_student else None
            )
            out.append(
                Reference(
                    chunks[i].double(),
                    pos,
                    rot,
                    float(t),
                    student_row,
                    eps[i : i + 1].cpu() if self.uses_student else None,
                )
            )
        return out

    def regenerates_at(self, t: float) -> bool:
        """Whether this policy re-generates its current chunk at t (its sampler's rule)."""
        return self.sampler.regenerates_at(self, t)

    def regenerate(self, t: float, history: WrenchHistory) -> Reference:
        """The current chunk re-generated at t from what the sampler kept and the
        wrench measured so far."""
        return self.regenerate_batch([self], [(t, history)])[0]

    def regenerate_batch(self, policies: list[Policy], queries: list[tuple]) -> list[Reference]:
        """The re-generations (t, history) of `policies` (replicas of this policy) in
        one network call."""
        return self.sampler.regenerate_batch(self, policies, queries)

    @property
    def latency_factor(self) -> float:
        """The simulated teacher latency relative to a plain query's (its sampler's)."""
        return self.sampler.latency_factor

    def _student_history(self, t: float, history: WrenchHistory) -> tuple[np.ndarray, np.ndarray]:
        """One student query's physical wrench input at t: (T, Dw) float32 (0 where padded) and its
        mask (T,) bool, by student_input: the episode's own history, a measured zero at every step,
        or the trial's donor."""
        if self.student_input == "zeroed":
            return np.zeros(
                (history.length, self.normalizer.wrench_mean.numel()), np.float32
            ), np.ones(history.length, bool)
        if self.student_input == "shuffled":
            if self._replay is None:
                raise RuntimeError(
                    "student_input=shuffled: call reset(seed) first (the trial seed picks "
                    "the donor)"
                )
            return self._replay.history(t)
        return history.raw(t)

    @torch.no_grad()
    def correct_batch(
        self, policies: list[Policy], queries: list[tuple]
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The student queries (query, obs, history) of `policies` (replicas of this policy, one per
        query) in one network call; each result is the one its policy's `correct` gives alone up to
        float rounding (the inputs are normalized and audited element for element)."""
        raw = [
            p._student_history(q.start_time, history)
            for p, (q, _, history) in zip(policies, queries, strict=True)
        ]
        values, mask = (torch.from_numpy(np.stack([r[i] for r in raw])) for i in range(2))
        force = self.normalizer.normalize_wrench_history(values, mask)
        for p, value in zip(policies, wrench_input_max(self.normalizer, force, mask), strict=True):
            p._record_input_max("student", value)
        state = self.normalizer.normalize_states(
            stack_rows([state_vector(obs) for _, obs, _ in queries])
        )
        given = [q[0].inputs for q in queries]
        context = Prefix(
            stack_rows([g["context"].tokens for g in given]),
            stack_rows([g["context"].mask for g in given]),
        )
        reference, timing = (
            stack_rows([g["reference"] for g in given]),
            stack_rows([g["timing"] for g in given]),
        )
        d_force, d_delay = self.student_inference(context, force, mask, state, reference, timing)
        return [(d_force[i : i + 1], d_delay[i : i + 1]) for i in range(len(queries))]


def usable_device(name: str) -> torch.device:
    """The torch device `name` names (cpu, cuda, cuda:1, mps), or a ValueError saying why this
    machine cannot use it (checked without creating a context on it)."""
    try:
        device = torch.device(name)
    except RuntimeError as err:
        raise ValueError(f"device {name!r}: {err}; name cpu, cuda, cuda:<index> or mps") from None
    counts = {
        "cpu": 1,
        "cuda": torch.cuda.device_count(),
        "mps": int(torch.backends.mps.is_available()),
    }
    if counts.get(device.type, 0) <= (device.index or 0):
        raise ValueError(
            f"device {name!r} is not usable here: this machine's torch has {counts['cuda']} CUDA "
            f"and {counts['mps']} MPS device(s); name cpu, or serve the teacher on a machine that "
            "has the device"
        )
    return device


def _check_same_normalizer(a: Normalizer, b: Normalizer) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    bad = [
        k
        for k in sa
        if k not in sb
        or sa[k].shape != sb[k].shape
        or not torch.allclose(sa[k].float(), sb[k].float())
    ]
    if bad:
        raise ValueError(
            f"the student's normalizer differs from the teacher's in {bad}: the student was "
            "trained on another teacher (retrain stage 3, or point run.root at the matching runs)"
        )


@dataclass(frozen=True)
class PolicySpec:
    """Everything a worker process needs to rebuild a method's policy (picklable, hashable)."""

    method: str
    teacher_ckpt: str
    student_ckpt: str | None
    reference_mode: str
    executor: ExecutorConfig
    cameras: tuple[str, ...]
    image_size: int
    history_s: float
    control_hz: float
    student_input: str = "measured"  # STUDENT_INPUTS
    # dataset directory of the shuffled donors (student_input=shuffled)
    wrench_bank: str | None = None
    # the student exported to ONNX, run by onnxruntime instead of the fused path
    student_onnx: str | None = None
    # how queries become chunks (a method's own, e.g. fdl.methods.rtc)
    sampler: ChunkSampler = ChunkSampler()
    # force | delay | both: a diagnostic whose corrections are true (fdl.deploy.oracle)
    oracle: str | None = None

    @property
    def label(self) -> str:
        """What its trials are called: the method's name, or `<method>:oracle_<which>`
        for a diagnostic."""
        return self.method if self.oracle is None else f"{self.method}:oracle_{self.oracle}"

    @property
    def direct(self) -> bool:
        return self.executor.direct_chunks


def build_policy(spec: PolicySpec) -> Policy:
    """Load the checkpoints of a PolicySpec (CPU, eval mode) into a Policy."""
    teacher = load_teacher(spec.teacher_ckpt, require_agnostic=spec.reference_mode == "agnostic")
    student = load_student(spec.student_ckpt) if spec.student_ckpt is not None else None
    inference = None
    if student is not None:
        student.requires_grad_(False)
        if spec.student_onnx is not None:
            inference = OnnxStudent(spec.student_onnx)
            inference.check_matches(student.student, spec.student_ckpt)
    bank = (
        None
        if spec.wrench_bank is None
        else WrenchBank.from_dataset(spec.wrench_bank, spec.history_s, spec.control_hz)
    )
    args = (
        spec.label,
        teacher,
        spec.executor,
        spec.reference_mode,
        spec.cameras,
        spec.image_size,
        spec.history_s,
        spec.control_hz,
    )
    kwargs = dict(
        student=student,
        student_input=spec.student_input,
        wrench_bank=bank,
        student_inference=inference,
        sampler=spec.sampler,
    )
    if spec.oracle is None:
        return Policy(*args, **kwargs)
    from fdl.deploy.oracle import OraclePolicy  # it subclasses Policy: imported where it is built

    return OraclePolicy(*args, oracle=spec.oracle, **kwargs)
