"""The agent loop of asynchronous deployment: a policy drives a simulator env at the control rate on SIMULATED time.

    policy = load_policy(cfg, "full")                    # or any docs/architecture.md sec. 6 method (VARIANTS)
    agent = AgentConfig.from_run_config(cfg)             # latencies, rates, episode end (the `deploy` section)
    env = make_env(task, cameras=True, config=RecorderConfig.with_image_size(cfg.data.image_size).env)
    result = run_episode(env, policy, agent, seed=100000, trace=True) -> EpisodeResult
        result.success, result.peak_force_n, result.peak_true_force_n, result.completion_s, result.trace ...

Time. Every decision runs on the episode clock t = tick / control_hz (obs["time"]); the models are
evaluated when a query STARTS and their results are handed to the executor with a simulated ready time,
so the outcome never depends on how fast the evaluating machine is (wall time is only reported).

Teacher (reference) queries, serial like the paper's ~5 Hz teacher. A query k starts on an image-frame
tick t_k when the previous query is ready (r_{k-1} <= t_k) and at least deploy.reference_period_s after
the previous start; it uses that frame's images, the instruction and S_k = the state at t_k, with noise
eps_k from torch.Generator(query_noise_seed(trial seed, k)) (fdl.data.schedule), and becomes ready at
    r_k = t_k + latency,  latency = reference_latency_s (direct_latency_s for the direct baselines, when set)
                                    + additional_latency_s + jitter (N(0, latency_jitter_s), seeded per trial)
so with the defaults (0.19 s, frames at 30 Hz) the references refresh every 0.2 s and the first one is
used from t = 0.19 s. The executor (fdl.deploy.executor) never uses a reference before its ready time.

Student queries. On every control tick that is a multiple of control_hz / student_hz, when the previous
student result is ready, the loop starts `executor.start_student_query(t)` (which pairs the query with
the latest ready reference), evaluates the student on those inputs, the normalized S_t and the wrench
history F_t, and completes it with ready time t + student_latency_s; with the paper's 2.4 ms the result
is first used at the next control tick. The wrench history is built by `WrenchHistory` on the grid and
with the normalization of training (fdl.conventions.timing.history_grid / hold_index, T = round(T_F f_c) + 1
samples, oldest first, causal zero-order hold, left padding masked, then
Normalizer.normalize_wrench_history). A measured-zero history is fdl.conventions.normalizer.measured_zero_history.

Input audit. The policy records, per episode, the largest absolute component of the PHYSICAL wrench history
(de-normalized from what the network received, N and N*m, padded steps excluded: wrench_input_max) over
every student query (result.student_wrench_input_max_n) and every teacher query that reads a wrench
(result.teacher_wrench_input_max_n); None where the network never receives a wrench.

Command. `executor.command(t)` -> absolute sim.Command (gripper clipped to [0, 1]); while no reference is
ready (the first ~0.19 s) the robot holds its initial pose. The episode ends like sim.recorder's expert
episodes: success held for hold_success_s (success, completion time = when the held success began),
failure (task failure or unstable physics) or the time limit. Over every observed tick: peak_force_n, the
peak (max over arms) of the estimated contact force norm low-pass filtered like a real robot's
(sim.wrench.ContactForceLowPass; the paper's peak force), and peak_true_force_n, the peak of the simulator's
true contact force norm (impact transients of the 1 kHz solver included).

Methods (docs/architecture.md sec. 6; `load_policy` finds the checkpoints through fdl.runs):
    full, demo_target, zero_wrench_query, no_schedule_replay, single_head, full_action: stage-2 teacher in its
        force-agnostic mode (zero_wrench_query: the stage-1 teacher on a measured-zero wrench) + the variant's
        stage-3 student
    reference_only, no_force_correction, no_delay_correction, zeroed_correction_input, shuffled_correction_input:
        the full model (stage-2 teacher + full student), changed at execution only (zeroed_correction_input: the
        student gets a measured-zero wrench history, mask True; shuffled_correction_input: the real wrench
        history of another episode at another time, fdl.deploy.wrench_bank)
    temporal_teacher (stage-1 teacher of run.teacher=full), forcevla, no_force_vla (their own stage-1
        teachers): direct chunk execution, the teacher in its CONDITIONED mode on the wrench history at t_k
        (no_force_vla has no force input)
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from fdl import runs
from fdl.conventions.layout import pack
from fdl.conventions.normalizer import Normalizer, measured_zero_history
from fdl.conventions.timing import TIME_EPS, history_grid, hold_index
from fdl.data.schedule import query_noise_seed
from fdl.deploy.executor import CLIP_KEYS, VARIANTS, Executor, ExecutorConfig, StudentQuery
from fdl.deploy.reference import Reference
from fdl.deploy.wrench_bank import WrenchBank
from fdl.models.prefix import Prefix

FORCEDELTA_METHODS = ("full", "demo_target", "zero_wrench_query", "no_schedule_replay", "single_head", "full_action")
EXECUTION_ABLATIONS = ("reference_only", "no_force_correction", "no_delay_correction", "zeroed_correction_input",
                       "shuffled_correction_input")
DIRECT_METHODS = ("temporal_teacher", "forcevla", "no_force_vla")
METHODS = FORCEDELTA_METHODS + EXECUTION_ABLATIONS + DIRECT_METHODS
assert set(METHODS) == set(VARIANTS), "every executor variant is an evaluable method"
REFERENCE_MODES = ("agnostic", "zero_wrench", "conditioned")
STUDENT_INPUTS = ("measured", "zeroed", "shuffled")  # the student's wrench: own history | measured zero | another's
SOURCES = ("hold", "reference", "student")  # trace codes 0, 1, 2: what commanded a tick
_JITTER_STREAM = 7  # SeedSequence spawn key of the per-trial latency jitter


# --- configuration ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AgentConfig:
    """Rates, simulated latencies and the episode end of the loop (seconds); validated at construction."""

    control_hz: float = 100.0
    image_hz: float = 30.0
    reference_latency_s: float = 0.19  # teacher forward pass (paper: 189.7 ms)
    direct_latency_s: float | None = None  # the direct baselines' teacher latency (None: reference_latency_s)
    latency_jitter_s: float = 0.0  # std of a normal jitter per teacher query (seeded per trial), clipped at >= 0
    additional_latency_s: float = 0.0  # added to every teacher query (latency-sensitivity study)
    reference_period_s: float = 0.0  # minimum time between teacher query starts (0: as soon as the previous is ready)
    student_hz: float = 100.0  # student query rate; control_hz / student_hz must be an integer
    student_latency_s: float = 0.0024  # student forward pass (paper: 2.43 ms)
    hold_success_s: float = 0.3
    time_limit_s: float | None = None  # None: the task's own limit

    def __post_init__(self):
        for name in ("control_hz", "image_hz", "student_hz"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"deploy/agent {name} must be finite and > 0, got {getattr(self, name)}")
        for name in ("reference_latency_s", "latency_jitter_s", "additional_latency_s", "reference_period_s",
                     "student_latency_s", "hold_success_s"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"deploy.{name} must be finite and >= 0, got {getattr(self, name)}")
        if self.direct_latency_s is not None and not (math.isfinite(self.direct_latency_s) and self.direct_latency_s >= 0):
            raise ValueError(f"deploy.direct_latency_s must be null or finite and >= 0, got {self.direct_latency_s}")
        if self.time_limit_s is not None and not (math.isfinite(self.time_limit_s) and self.time_limit_s > 0):
            raise ValueError(f"deploy.time_limit_s must be null or > 0, got {self.time_limit_s}")
        ratio = self.control_hz / self.student_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(f"deploy.student_hz={self.student_hz} must divide the control rate {self.control_hz} "
                             "(a student query starts on a control tick)")

    @property
    def student_every(self) -> int:
        """Control ticks between student query starts."""
        return int(round(self.control_hz / self.student_hz))

    def teacher_latency_s(self, direct: bool) -> float:
        """Nominal latency of one teacher query (before jitter), additional latency included."""
        base = self.direct_latency_s if direct and self.direct_latency_s is not None else self.reference_latency_s
        return base + self.additional_latency_s

    @classmethod
    def from_run_config(cls, cfg: DictConfig, **overrides) -> AgentConfig:
        """From a run config: rates from `data`, latencies and the episode end from `deploy`."""
        d = cfg.deploy
        values = dict(control_hz=float(cfg.data.control_hz), image_hz=float(cfg.data.image_hz),
                      reference_latency_s=float(d.reference_latency_s),
                      direct_latency_s=None if d.direct_latency_s is None else float(d.direct_latency_s),
                      latency_jitter_s=float(d.latency_jitter_s), additional_latency_s=float(d.additional_latency_s),
                      reference_period_s=float(d.reference_period_s), student_hz=float(d.student_hz),
                      student_latency_s=float(d.student_latency_s), hold_success_s=float(d.hold_success_s),
                      time_limit_s=None if d.time_limit_s is None else float(d.time_limit_s))
        values.update(overrides)
        return cls(**values)


# --- inputs -------------------------------------------------------------------------------------------


class WrenchHistory:
    """The causal estimated-wrench history of training (fdl.data.windows) from samples streamed at the control rate.

        h = WrenchHistory(history_s=0.1, rate_hz=100.0, n_arms=A)
        h.append(t, obs["wrench"] (A, 6))              # every control tick, in time order
        values (T, 6A) float32, mask (T,) bool = h.raw(t)   # == fdl.data.windows.wrench_histories at t
        force (1, T, 6A), mask (1, T) = h.normalized(t, normalizer)   # normalize_wrenches(values) * mask

    Only the last T + 8 samples are kept: exact as long as samples come at least at the grid rate (the loop
    appends one per control tick). Grid points before the first sample of the episode are padding.
    """

    def __init__(self, history_s: float, rate_hz: float, n_arms: int):
        if not (history_s >= 0 and rate_hz > 0):
            raise ValueError(f"history_s must be >= 0 and rate_hz > 0, got {history_s} and {rate_hz}")
        self.history_s, self.rate_hz, self.n_arms = float(history_s), float(rate_hz), int(n_arms)
        self.length = int(round(self.history_s * self.rate_hz)) + 1
        self.reset()

    def reset(self) -> None:
        self._times: deque[float] = deque(maxlen=self.length + 8)
        self._values: deque[np.ndarray] = deque(maxlen=self.length + 8)
        self._first: float | None = None

    def append(self, t: float, wrench) -> None:
        w = np.asarray(wrench, np.float64)
        if w.shape != (self.n_arms, 6):
            raise ValueError(f"a wrench sample must be ({self.n_arms}, 6), got {w.shape}")
        if not np.all(np.isfinite(w)):
            raise ValueError(f"the wrench estimate at t={t:.3f} s contains NaN or inf: {w.tolist()}")
        t = float(t)
        if self._times and t <= self._times[-1] + TIME_EPS:
            raise ValueError(f"wrench samples must come in increasing time order: t={t} after {self._times[-1]}")
        if self._first is None:
            self._first = t
        self._times.append(t)
        self._values.append(w.copy())

    def raw(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(T, 6A) float32 unnormalized history at t (0 where padded) and its mask (T,) bool."""
        grid = history_grid(np.array([float(t)]), self.history_s, self.rate_hz)[0]
        if not self._times:
            return np.zeros((self.length, 6 * self.n_arms), np.float32), np.zeros(self.length, bool)
        times = np.fromiter(self._times, np.float64, len(self._times))
        idx, valid = hold_index(times, grid)
        valid &= grid >= self._first - TIME_EPS
        values = np.stack(self._values)[idx].reshape(self.length, -1)
        return (values * valid[:, None]).astype(np.float32), valid

    def normalized(self, t: float, normalizer: Normalizer) -> tuple[torch.Tensor, torch.Tensor]:
        """(1, T, 6A) normalized history (0 where padded) and mask (1, T), as stage 3 builds them."""
        values, mask = (torch.from_numpy(x)[None] for x in self.raw(t))
        with torch.no_grad():
            return normalizer.normalize_wrench_history(values, mask), mask


def wrench_input_max(normalizer: Normalizer, force: torch.Tensor, mask: torch.Tensor) -> float:
    """Largest |component| (N, N*m) of a network wrench input (B, T, Dw), mask (B, T), de-normalized, padding excluded.

    De-normalized in float64 and rounded to 1e-6 (1 uN, far below the 0.2 N estimate noise), so the float32
    round trip of a measured 0 N reads exactly 0.0; 0.0 when every step is padded.
    """
    raw = force.double() * normalizer.wrench_std.double() + normalizer.wrench_mean.double()
    valid = raw[mask.bool()]
    return round(float(valid.abs().max()), 6) if valid.numel() else 0.0


def state_vector(obs: dict) -> torch.Tensor:
    """(1, 10A) float32 absolute state [p, R as 6D, gripper] per arm from an observation (unnormalized)."""
    pos, rot, grip = (torch.from_numpy(np.asarray(obs[k], np.float64)) for k in ("tcp_pos", "tcp_rot", "gripper"))
    return pack(pos, rot, grip).float()[None]


def image_batch(obs: dict, cameras: tuple[str, ...], size: int) -> torch.Tensor:
    """(1, C, 3, S, S) uint8 from obs["images"] in the training camera order; a clear error for a missing camera."""
    images = obs.get("images")
    if images is None:
        raise ValueError(f"no camera frame in the observation at t={obs.get('time')}: a teacher query needs one")
    missing = [c for c in cameras if c not in images]
    if missing:
        raise ValueError(f"cameras {missing} (data.cameras) are not rendered by this env; it renders {sorted(images)}")
    frames = []
    for cam in cameras:
        frame = np.asarray(images[cam])
        if frame.shape != (size, size, 3) or frame.dtype != np.uint8:
            raise ValueError(f"camera {cam!r} gives {frame.dtype} {frame.shape}, the models were trained on uint8 "
                             f"({size}, {size}, 3) (data.image_size)")
        frames.append(frame)
    return torch.from_numpy(np.stack(frames).transpose(0, 3, 1, 2).copy())[None]


def reference_noise(seed: int, k: int, shape: tuple[int, ...]) -> torch.Tensor:
    """eps_k (1, H, Da) of reference query k of the trial with this seed (deterministic)."""
    g = torch.Generator().manual_seed(query_noise_seed(int(seed), int(k)))
    return torch.randn((1, *shape), generator=g)


# --- policies -----------------------------------------------------------------------------------------


class Policy:
    """One evaluated method: how teacher queries produce references and whether a student corrects them.

    reset(seed)                                          (a new episode: the trial seed picks a shuffled donor)
    reference(t, obs, history, eps) -> Reference          (teacher query at frame tick t; eps (1, H, Da))
    correct(query, obs, history) -> (dF_hat, dD_hat)     (student query; only when `uses_student`)
    input_max: {"student": float | None, "teacher": float | None} this episode's wrench_input_max per network
    `executor` composes the commands (fdl.deploy.executor); `direct` marks the direct-chunk baselines.
    student_input: measured (the episode's own history) | zeroed (measured zero) | shuffled (from `wrench_bank`).
    """

    def __init__(self, name: str, teacher, executor_config: ExecutorConfig, reference_mode: str, cameras, image_size: int,
                 history_s: float, control_hz: float, student=None, student_input: str = "measured",
                 wrench_bank: WrenchBank | None = None):
        if reference_mode not in REFERENCE_MODES:
            raise ValueError(f"reference_mode must be one of {REFERENCE_MODES}, got {reference_mode!r}")
        if student_input not in STUDENT_INPUTS:
            raise ValueError(f"student_input must be one of {STUDENT_INPUTS}, got {student_input!r}")
        if (student_input == "shuffled") != (wrench_bank is not None):
            raise ValueError("student_input=shuffled needs a wrench_bank, and only it uses one")
        self.name, self.teacher, self.student = name, teacher, student
        self.reference_mode, self.student_input, self.wrench_bank = reference_mode, student_input, wrench_bank
        self.cameras, self.image_size = tuple(cameras), int(image_size)
        self.history_s, self.control_hz = float(history_s), float(control_hz)
        self.n_arms = int(teacher.n_arms)
        self.normalizer: Normalizer = teacher.normalizer
        if student is not None:
            _check_same_normalizer(teacher.normalizer, student.normalizer)
            if student.student.k_steps != executor_config.k_steps:
                raise ValueError(f"the student predicts K={student.student.k_steps} steps, the executor composes "
                                 f"K={executor_config.k_steps}")
        self.executor = Executor(executor_config, self.normalizer, self.n_arms)
        if self.uses_student and student is None:
            raise ValueError(f"method {name!r} executes student corrections: it needs a student")
        self.direct = executor_config.direct_chunks
        self._instruction: tuple[str, tuple[torch.Tensor, torch.Tensor]] | None = None
        self.reset()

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
        return WrenchHistory(self.history_s, self.control_hz, self.n_arms)

    def reset(self, seed: int | None = None) -> None:
        """A new episode (of the trial with this seed): forget references, queries and the input audit."""
        self.executor.reset()
        self.input_max: dict[str, float | None] = {"student": None, "teacher": None}
        self._replay = None if self.wrench_bank is None or seed is None else self.wrench_bank.replay(seed)

    def _audit(self, network: str, force: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Record what `network` receives (wrench_input_max) and pass the input through."""
        value, seen = wrench_input_max(self.normalizer, force, mask), self.input_max[network]
        self.input_max[network] = value if seen is None else max(seen, value)
        return force, mask

    def _tokens(self, instruction: str) -> tuple[torch.Tensor, torch.Tensor]:
        if self._instruction is None or self._instruction[0] != instruction:
            self._instruction = (instruction, self.teacher.encode_instructions([instruction]))
        return self._instruction[1]

    @torch.no_grad()
    def reference(self, t: float, obs: dict, instruction: str, history: WrenchHistory, eps: torch.Tensor) -> Reference:
        """The teacher query started at frame tick t: its chunk relative to S_k = the state at t."""
        teacher = self.teacher
        tokens, token_mask = self._tokens(instruction)
        prefix = teacher.encode_prefix(image_batch(obs, self.cameras, self.image_size), tokens, token_mask)
        state = self.normalizer.normalize_states(state_vector(obs))
        if self.reference_mode == "agnostic":
            chunk = teacher.sample(prefix, state, None, eps, "agnostic")
        elif self.reference_mode == "zero_wrench":
            force = self._audit("teacher", *measured_zero_history(self.normalizer, 1, history.length))
            chunk = teacher.sample(prefix, state, force, eps, "conditioned")
        else:  # direct execution of the force-conditioned teacher (no_force_vla: no force input at all)
            force = None
            if teacher.force_encoder is not None:
                force = self._audit("teacher", *history.normalized(t, self.normalizer))
            chunk = teacher.sample(prefix, state, force, eps, "conditioned")
        pos = torch.from_numpy(np.asarray(obs["tcp_pos"], np.float64))
        rot = torch.from_numpy(np.asarray(obs["tcp_rot"], np.float64))
        context = Prefix(prefix.tokens, prefix.mask) if self.uses_student else None
        return Reference(chunk[0].double(), pos, rot, float(t), context)

    @torch.no_grad()
    def correct(self, query: StudentQuery, obs: dict, history: WrenchHistory) -> tuple[torch.Tensor, torch.Tensor]:
        """(dF_hat, dD_hat) (1, K, 9A) for a student query started at query.start_time (= the current tick)."""
        t = query.start_time
        if self.student_input == "zeroed":
            force, mask = measured_zero_history(self.normalizer, 1, history.length)
        elif self.student_input == "shuffled":
            if self._replay is None:
                raise RuntimeError("student_input=shuffled: call reset(seed) first (the trial seed picks the donor)")
            values, mask = (torch.from_numpy(x)[None] for x in self._replay.history(t))
            force = self.normalizer.normalize_wrench_history(values, mask)
        else:
            force, mask = history.normalized(t, self.normalizer)
        self._audit("student", force, mask)
        state = self.normalizer.normalize_states(state_vector(obs))
        inputs = query.inputs
        return self.student.student(inputs["context"], force, mask, state, inputs["reference"], inputs["timing"])


def _check_same_normalizer(a: Normalizer, b: Normalizer) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    bad = [k for k in sa if k not in sb or sa[k].shape != sb[k].shape or not torch.allclose(sa[k].float(), sb[k].float())]
    if bad:
        raise ValueError(f"the student's normalizer differs from the teacher's in {bad}: the student was trained on "
                         "another teacher (retrain stage 3, or point run.root at the matching runs)")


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
    wrench_bank: str | None = None  # dataset directory of the shuffled donors (student_input=shuffled)

    @property
    def direct(self) -> bool:
        return self.executor.direct_chunks


def method_kind(method: str) -> str:
    """forcedelta | execution | direct."""
    if method in FORCEDELTA_METHODS:
        return "forcedelta"
    if method in EXECUTION_ABLATIONS:
        return "execution"
    if method in DIRECT_METHODS:
        return "direct"
    raise KeyError(f"unknown method {method!r}; choose from {list(METHODS)}")


def method_config(cfg: DictConfig, method: str) -> DictConfig:
    """The run config whose checkpoints a method uses: the base config plus the method's overlay, if any.

    `cfg` must describe the full model (run.variant = run.teacher = full): methods add their own overlay
    (configs/ablations/<m>.yaml for the retrained variants, configs/baselines/<m>.yaml for forcevla and
    no_force_vla), so evaluating several methods from one command line needs no per-method overlays.
    """
    from fdl.config import ConfigError, overlay_path

    kind = method_kind(method)
    if cfg.run.variant != "full" or cfg.run.teacher != "full":
        raise ConfigError(f"fdl eval composes each method's overlay itself: pass the base config (run.variant=full, "
                          f"run.teacher=full), not run.variant={cfg.run.variant} run.teacher={cfg.run.teacher} "
                          f"(drop the ablation/baseline overlay and list the method in --methods)")
    if kind == "execution" or method in ("full", "temporal_teacher"):
        return cfg
    folder = "baselines" if method in ("forcevla", "no_force_vla") else "ablations"
    merged = OmegaConf.merge(cfg, OmegaConf.load(overlay_path(f"{folder}/{method}")))
    if merged.run.variant != method:
        raise ConfigError(f"configs/{folder}/{method}.yaml must set run.variant={method}, got {merged.run.variant}")
    return merged


def required_stage(method: str) -> str:
    """The training stage whose (finished) run a method deploys; its upstream is trained by fdl.train.ensure."""
    kind = method_kind(method)
    if kind == "direct":
        return "stage1"
    return "stage2" if method == "reference_only" else "stage3"


def policy_spec(cfg: DictConfig, method: str) -> PolicySpec:
    """Find a method's checkpoints (fdl.runs, deploy.checkpoint = last | best) and its execution settings."""
    from fdl.data.datamodule import dataset_dir
    from fdl.train import upstream

    kind, mcfg = method_kind(method), method_config(cfg, method)
    student_input = {"zeroed_correction_input": "zeroed", "shuffled_correction_input": "shuffled"}.get(method,
                                                                                                       "measured")
    which = str(cfg.deploy.checkpoint)
    clips = {k: float(cfg.deploy[k]) for k in CLIP_KEYS}
    executor = ExecutorConfig.for_variant(method, **clips, image_hz=float(cfg.data.image_hz),
                                          k_steps=int(mcfg.student.K))
    if kind == "direct":
        teacher, student, mode = runs.checkpoint(mcfg, "stage1", which), None, "conditioned"
    else:
        teacher_stage = upstream("stage3", mcfg)  # stage2, or stage1 for zero_wrench_query
        teacher = runs.checkpoint(mcfg, teacher_stage, which)
        mode = "zero_wrench" if mcfg.targets.reference == "zero_wrench" else "agnostic"
        student = None if method == "reference_only" else runs.checkpoint(mcfg, "stage3", which)
    for path, stage in ((teacher, None), (student, "stage3")):
        if path is not None and not path.is_file():
            raise FileNotFoundError(f"method {method!r} needs {path}, which does not exist: train it with `fdl train "
                                    f"{stage or required_stage(method)} ...` (fdl eval trains what is missing unless "
                                    "--no-train)")
    return PolicySpec(method=method, teacher_ckpt=str(teacher), student_ckpt=None if student is None else str(student),
                      reference_mode=mode, executor=executor, cameras=tuple(cfg.data.cameras),
                      image_size=int(cfg.data.image_size), history_s=float(cfg.data.force_history_s),
                      control_hz=float(cfg.data.control_hz), student_input=student_input,
                      wrench_bank=str(dataset_dir(cfg)) if student_input == "shuffled" else None)


def build_policy(spec: PolicySpec) -> Policy:
    """Load the checkpoints of a PolicySpec (CPU, eval mode) into a Policy."""
    from fdl.stages.stage2 import load_teacher
    from fdl.stages.stage3 import load_student

    teacher = load_teacher(spec.teacher_ckpt, require_agnostic=spec.reference_mode == "agnostic")
    student = load_student(spec.student_ckpt) if spec.student_ckpt is not None else None
    if student is not None:
        student.requires_grad_(False)
    bank = None if spec.wrench_bank is None else WrenchBank.from_dataset(spec.wrench_bank, spec.history_s,
                                                                          spec.control_hz)
    return Policy(spec.method, teacher, spec.executor, spec.reference_mode, spec.cameras, spec.image_size,
                  spec.history_s, spec.control_hz, student=student, student_input=spec.student_input,
                  wrench_bank=bank)


def load_policy(cfg: DictConfig, method: str) -> Policy:
    """The policy of a method (a docs/architecture.md sec. 6 variant name) from the finished runs of `cfg`."""
    return build_policy(policy_spec(cfg, method))


# --- the loop -----------------------------------------------------------------------------------------


@dataclass
class EpisodeResult:
    """One evaluated episode. `trace` (when asked): per-tick arrays, see `run_episode`."""

    method: str
    seed: int
    success: bool
    failed: bool  # the task failed or the physics diverged
    completion_s: float | None  # when the final, held success began
    peak_force_n: float  # peak of the filtered estimated contact force norm (ContactForceLowPass), max over arms
    duration_s: float  # simulated
    safety_stop: bool  # the simulator's safety reflex stopped the arm (a failed episode)
    reference_queries: int
    student_queries: int
    student_fraction: float  # fraction of ticks commanded by a student result
    wall_s: float  # evaluating machine, for information only
    peak_true_force_n: float = math.nan  # peak norm of the true contact force over the episode and arms
    student_wrench_input_max_n: float | None = None  # Policy.input_max (None: the network got no wrench)
    teacher_wrench_input_max_n: float | None = None
    trace: dict[str, np.ndarray] | None = None
    frames: list[np.ndarray] | None = field(default=None, repr=False)

    def row(self) -> dict:
        """The scalar fields (JSON/CSV friendly)."""
        return {k: getattr(self, k) for k in ("method", "seed", "success", "failed", "completion_s", "peak_force_n",
                                               "duration_s", "safety_stop", "reference_queries", "student_queries",
                                               "student_fraction", "wall_s", "peak_true_force_n",
                                               "student_wrench_input_max_n", "teacher_wrench_input_max_n")}


class _Trace:
    def __init__(self, n_arms: int):
        self.n_arms = n_arms
        self.rows: dict[str, list] = {k: [] for k in (
            "time", "wrench", "true_wrench", "tcp_pos", "command_pos", "source", "reference_id", "query_id", "step",
            "cache_age_s", "filtered_force_n", "correction_m", "force_correction_m", "delay_correction_m")}

    def add(self, **row) -> None:
        for k, v in row.items():
            self.rows[k].append(v)

    def arrays(self) -> dict[str, np.ndarray]:
        out = {k: np.asarray(v) for k, v in self.rows.items()}
        out["time"] = out["time"].astype(np.float64)
        return out


def _corrections(policy: Policy, cmd, queries: dict[int, StudentQuery]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Translational correction of a student command per arm (m): total, force part, delay part (NaN if unknown).

    The executor's own composition (Executor.composition), so the trace shows the clipped parts it executed.
    """
    nan = np.full(policy.n_arms, np.nan)
    query = queries.get(cmd.query_id)
    if query is None or query.result is None:
        return nan, nan, nan
    executor = policy.executor
    parts = executor.composition(query, cmd.step)
    metres = [nan if x is None else executor.clip.magnitude(x, parts.reference)[0].numpy() / 1000.0
              for x in (parts.total, parts.force, parts.delay)]
    return metres[0], metres[1], metres[2]


def run_episode(env, policy: Policy, config: AgentConfig, seed: int, *, trace: bool = False,
                video_camera: str | None = None) -> EpisodeResult:
    """Run one episode of `policy` in `env` from `env.reset(seed)` (see the module doc for the timeline).

    env: a sim Env (or anything with reset(seed) -> obs, step(sim.Command) -> obs, success(), failed(), safety_stopped(),
    true_contact_wrench() (A, 6), n_arms and task.time_limit / task.instruction). With `trace`, result.trace
    holds per tick (N ticks, A arms): time (N,), wrench / true_wrench (N, A, 6) estimated and true contact
    wrench, tcp_pos / command_pos (N, A, 3), source (N,) index into SOURCES, reference_id / query_id / step
    (N,) (-1 where none), cache_age_s (N,) t - t_k of the reference in use (NaN while holding), the filtered
    estimated contact force norm filtered_force_n (N, A) (ContactForceLowPass), and the translational correction
    of student commands (N, A) in m: correction_m (command minus the reference alone at t_j),
    force_correction_m / delay_correction_m (the clipped dF_hat / dD_hat parts; NaN elsewhere).
    With `video_camera`, result.frames holds that camera's frames (H, W, 3) uint8.
    """
    from sim import Command as SimCommand
    from sim.wrench import ContactForceLowPass

    wall_start = time.perf_counter()
    hz = config.control_hz
    obs = env.reset(seed=seed)
    policy.reset(seed)
    lowpass = ContactForceLowPass(policy.n_arms, rate_hz=hz)
    executor, history = policy.executor, policy.history()
    instruction = env.task.instruction
    limit = env.task.time_limit if config.time_limit_s is None else config.time_limit_s
    limit_ticks, hold_ticks = round(limit * hz), round(config.hold_success_s * hz)
    latency = config.teacher_latency_s(policy.direct)
    jitter = np.random.default_rng(np.random.SeedSequence([int(seed)], spawn_key=(_JITTER_STREAM,)))
    hold = SimCommand(np.asarray(obs["tcp_pos"], float).copy(), np.asarray(obs["tcp_rot"], float).copy(),
                      np.clip(np.asarray(obs["gripper"], float), 0.0, 1.0).copy())
    recorder = _Trace(policy.n_arms) if trace else None
    frames = [] if video_camera is not None else None
    query_times: dict[int, float] = {}
    n_refs = n_student = student_ticks = 0
    last_ref_start, ref_ready, student_ready = -math.inf, -math.inf, -math.inf
    success_tick, peak, peak_true, tick = None, 0.0, 0.0, 0
    while True:
        true_wrench = np.asarray(env.true_contact_wrench(), float)
        peak_true = max(peak_true, float(np.linalg.norm(true_wrench[:, :3], axis=1).max()))
        filtered = lowpass.update(obs["wrench"])
        peak = max(peak, float(filtered.max()))
        if success_tick is not None and tick - success_tick >= hold_ticks:
            break
        if env.failed() or (success_tick is None and tick >= limit_ticks):
            break
        t = float(obs["time"])
        if abs(t * hz - tick) > 1e-6:
            raise ValueError(f"the env's clock reads {t} s at control tick {tick}: it does not step at {hz} Hz")
        history.append(t, obs["wrench"])
        if frames is not None and "images" in obs:
            frames.append(np.asarray(obs["images"][video_camera]).copy())

        # teacher: serial queries on frame ticks; the chunk is computed now and usable `latency` later
        if ("images" in obs and ref_ready <= t + TIME_EPS
                and t - last_ref_start >= config.reference_period_s - TIME_EPS):
            eps = reference_noise(seed, n_refs, (policy.horizon, policy.action_dim))
            lat = latency
            if config.latency_jitter_s > 0:
                lat = max(0.0, latency + float(jitter.normal(0.0, config.latency_jitter_s)))
            ref = policy.reference(t, obs, instruction, history, eps)
            rid = executor.submit_reference(ref, ready_time=t + lat)
            query_times[rid] = t
            last_ref_start, ref_ready = t, t + lat
            n_refs += 1

        # student: queries on its tick grid, usable from t + student_latency on (the next tick at 2.4 ms)
        if policy.uses_student and tick % config.student_every == 0 and student_ready <= t + TIME_EPS:
            query = executor.start_student_query(t)
            if query is not None:
                result = policy.correct(query, obs, history)
                ready = t + config.student_latency_s
                executor.complete_student_query(query.id, result, ready_time=ready)
                student_ready = ready
                n_student += 1

        cmd = executor.command(t)
        if cmd is None:
            command, source = hold, 0
        else:
            command = SimCommand(cmd.pos.numpy().copy(), cmd.rot.numpy().copy(),
                                 np.clip(cmd.gripper.numpy(), 0.0, 1.0).copy())
            source = SOURCES.index(cmd.source)
            student_ticks += source == 2
        if recorder is not None:
            nan = np.full(policy.n_arms, np.nan)
            total = force_part = delay_part = nan
            if cmd is not None and cmd.source == "student":
                total, force_part, delay_part = _corrections(policy, cmd, {q.id: q for q in executor.queries()})
            recorder.add(time=t, wrench=np.asarray(obs["wrench"], float).copy(), true_wrench=true_wrench,
                         tcp_pos=np.asarray(obs["tcp_pos"], float).copy(), command_pos=command.pos.copy(),
                         source=source, reference_id=-1 if cmd is None else cmd.reference_id,
                         query_id=-1 if cmd is None or cmd.query_id is None else cmd.query_id,
                         step=-1 if cmd is None or cmd.step is None else cmd.step,
                         cache_age_s=np.nan if cmd is None else t - query_times[cmd.reference_id],
                         filtered_force_n=filtered,
                         correction_m=total, force_correction_m=force_part, delay_correction_m=delay_part)
        obs = env.step(command)
        tick += 1
        success_tick = (tick if success_tick is None else success_tick) if env.success() else None
    failed = bool(env.failed())
    success = success_tick is not None and not failed
    return EpisodeResult(
        method=policy.name, seed=int(seed), success=success, failed=failed,
        completion_s=success_tick / hz if success else None, peak_force_n=peak, duration_s=tick / hz,
        safety_stop=bool(env.safety_stopped()), reference_queries=n_refs, student_queries=n_student,
        student_fraction=student_ticks / max(tick, 1),
        wall_s=time.perf_counter() - wall_start, peak_true_force_n=peak_true,
        student_wrench_input_max_n=policy.input_max["student"], teacher_wrench_input_max_n=policy.input_max["teacher"],
        trace=None if recorder is None else recorder.arrays(), frames=frames)
