"""The structured schema of a run: every key, its type, its default and its valid values; every
section's dataclass.

The defaults here are the one source: configs/base.yaml states the same values (tests/test_config.py
keeps the two equal), and the deployment settings (fdl.deploy AgentConfig, ExecutorConfig) take
theirs from these sections.

OmegaConf validates every overlay and command-line override against these dataclasses, so a typo
or a wrong type is an error naming the key, never a silently ignored setting; each key's rule
(fdl.config.checks) then rejects an out-of-range value or an unknown choice before a run starts.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from fdl.config.checks import (
    ANY,
    AT_LEAST_ONE,
    DROPOUT,
    NON_NEGATIVE,
    OPEN_UNIT,
    POSITIVE,
    RULE,
    SEED,
    Name,
    OneOf,
    OrNone,
    Range,
    Text,
    value,
)
from fdl.config.sections import section_dataclass
from fdl.conventions.layout import FORCE_PER_ARM
from fdl.methods import CORE_ARCHITECTURE, NETWORK_PACKAGES
from sim import TASKS

ACCELERATORS = ("cpu", "gpu", "cuda", "mps", "auto")
FORCE_ENCODERS = (
    "tcn",
    "instant",
    "none",
)  # TCN over the history | latest wrench only | no force input
# the force history's signal: TCP wrench | external joint torques J(q)^T w
FORCE_SIGNALS = tuple(FORCE_PER_ARM)
# the stage-1 model: the core's temporal teacher, or a method package's own network
# (fdl.methods.network_package)
ARCHITECTURES = (CORE_ARCHITECTURE, *NETWORK_PACKAGES)
HEADS = ("separate", "single")  # student heads: W_force + W_delay | one head on dF + dD
STUDENT_BACKENDS = (
    "torch",
    "onnx",
)  # what runs the deployed student: its fused torch path | onnxruntime
PRECISIONS = ("32-true", "32", "64-true", "64", "16-mixed", "bf16-mixed", "16-true", "bf16-true")


@dataclass
class RunConfig:
    profile: str = value("small", Name())  # smoke | small | paper (the profile overlays set it)
    teacher: str = value("full", Name())  # which stage-1 teacher: full | forcevla | no_force_vla
    # method variant (docs/architecture.md sec. 6), names the stage-3 run
    variant: str = value("full", Name())
    root: str = value("runs", Text())
    seed: int = value(0, SEED)


@dataclass
class TaskConfig:
    name: str = value("usb_insertion", OneOf(TASKS))
    variant: str = value("default", Name())


@dataclass
class DataConfig:
    root: str = value("data", Text())
    # demonstrations to collect and train on (>= 2: a train/val split)
    episodes: int = value(60, Range(2))
    collect_workers: int = value(2, AT_LEAST_ONE)
    collect_seed: int = value(0, SEED)
    val_fraction: float = value(0.2, OPEN_UNIT)
    split_seed: int = value(0, SEED)
    # null: the task's own cameras (sim.task_cameras: external, then each arm's wrist),
    # filled in by compose
    cameras: list[str] | None = value(None, OrNone(Name(unique_list=True)))
    image_size: int = value(64, AT_LEAST_ONE)
    # The controller's approach guard (sim.controller.SafetyLimits) while the experts demonstrate;
    # false collects into `<task>-<variant>-<size>px-unguarded` and names every run of it
    # `...-unguarded` (fdl.runs)
    approach_guard: bool = value(True, ANY)
    image_hz: float = value(30.0, POSITIVE)
    control_hz: float = value(100.0, POSITIVE)
    force_history_s: float = value(0.1, POSITIVE)  # T_F
    batch_size: int = value(32, AT_LEAST_ONE)
    num_workers: int = value(0, NON_NEGATIVE)
    # random shift of the training images by up to this many pixels (stages 1-2;
    # fdl.stages.recipe); 0: off
    augment_shift_px: int = value(0, NON_NEGATIVE)


@dataclass
class TCNConfig:
    channels: int = value(32, AT_LEAST_ONE)
    kernel_size: int = value(3, AT_LEAST_ONE)
    dilations: list[int] = value([1, 2, 4], AT_LEAST_ONE)


@dataclass
class ImplicitRDPConfig:
    """The implicit_rdp policy's virtual-target regularization (fdl.methods.implicit_rdp.slow_fast):
    its loss weight and the impedance model's stiffness K, the simulated controller's
    (sim.controller.ImpedanceGains; a test keeps them equal)."""

    virtual_target_weight: float = value(1.0, NON_NEGATIVE)
    stiffness_translation: float = value(800.0, POSITIVE)  # N/m
    stiffness_rotation: float = value(40.0, POSITIVE)  # N*m/rad


@dataclass
class ModelConfig:
    d_model: int = value(96, AT_LEAST_ONE)
    n_heads: int = value(4, AT_LEAST_ONE)
    vision_channels: list[int] = value([16, 32, 64], AT_LEAST_ONE)
    vision_tokens: int = value(16, AT_LEAST_ONE)  # spatial tokens per camera (a square number)
    prefix_layers: int = value(2, AT_LEAST_ONE)
    expert_layers: int = value(2, AT_LEAST_ONE)
    dropout: float = value(0.0, DROPOUT)
    force_encoder: str = value("tcn", OneOf(FORCE_ENCODERS))  # tcn | instant | none
    # What the force history holds: the TCP wrench estimate (6 per arm) or the external joint
    # torques the wrench stands for, J(q)^T w (7 per arm, fdl.data.joint_torques; TA-VLA's
    # input, baselines/ta_vla)
    force_signal: str = value("wrench", OneOf(FORCE_SIGNALS))
    # TA-VLA's auxiliary output: a linear head on the action tokens' final hidden states predicts
    # the normalized joint torques at the chunk's H step times, an MSE over the valid steps added to
    # the flow loss with torque_loss_weight (default 1: the two objectives weighed alike, as in a
    # joint action-torque objective)
    torque_head: bool = value(False, ANY)
    torque_loss_weight: float = value(1.0, NON_NEGATIVE)
    tcn: TCNConfig = field(default_factory=TCNConfig)
    horizon: int = value(50, AT_LEAST_ONE)  # H
    max_instruction_tokens: int = value(16, AT_LEAST_ONE)
    # teacher: the temporal teacher (fdl.models.temporal_teacher) | implicit_rdp: the ImplicitRDP
    # baseline's slow-fast policy (fdl.methods.implicit_rdp.slow_fast), a stage-1 run of its own
    architecture: str = value("teacher", OneOf(ARCHITECTURES))
    implicit_rdp: ImplicitRDPConfig = field(default_factory=ImplicitRDPConfig)


@dataclass
class FlowConfig:
    beta_a: float = value(1.5, POSITIVE)
    beta_b: float = value(1.0, POSITIVE)
    tau_min: float = value(0.001, Range(0, 1, high_open=True))
    sample_steps: int = value(10, AT_LEAST_ONE)


@dataclass
class AdapterConfig:
    rank: int = value(8, AT_LEAST_ONE)  # rho


@dataclass
class OptimConfig:
    lr: float = value(3e-4, POSITIVE)
    weight_decay: float = value(1e-4, NON_NEGATIVE)
    warmup_steps: int = value(100, NON_NEGATIVE)
    max_steps: int = value(3000, AT_LEAST_ONE)
    grad_clip: float = value(1.0, NON_NEGATIVE)  # 0: no clipping
    val_every_steps: int = value(250, AT_LEAST_ONE)
    # exponential moving average of the weights, validated, checkpointed and deployed
    # (fdl.stages.recipe); 0: off
    ema_decay: float = value(0.0, Range(0.0, 1.0, high_open=True))


@dataclass(frozen=True)
class ScheduleConfig:
    """Distributions of the reference-query schedule (seconds); validated at construction."""

    period_min_s: float = 0.15
    period_max_s: float = 0.40
    latency_mean_s: float = 0.19
    latency_jitter_s: float = 0.02  # std of the normal latency distribution
    latency_min_s: float = 0.05  # the latency distribution is clipped below at this value
    # + U(0, max) per query: widens the ages to deployment's (0: today's schedule)
    latency_extra_max_s: float = 0.0
    serial: bool = True  # a new reference query starts only once the previous one is ready
    correction_hz: float = 100.0
    current_only: bool = False  # no_schedule_replay ablation: t_k = t, zero latency

    def __post_init__(self):
        for name in ("period_min_s", "period_max_s", "latency_min_s", "correction_hz"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(
                    f"schedule.{name} must be finite and > 0, got {getattr(self, name)}"
                )
        if self.period_max_s < self.period_min_s:
            raise ValueError(
                f"schedule.period_max_s={self.period_max_s} < "
                f"schedule.period_min_s={self.period_min_s}"
            )
        for name in ("latency_jitter_s", "latency_extra_max_s"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(
                    f"schedule.{name} must be finite and >= 0, got {getattr(self, name)}"
                )
        if not (math.isfinite(self.latency_mean_s) and self.latency_mean_s >= self.latency_min_s):
            raise ValueError(
                f"schedule.latency_mean_s={self.latency_mean_s} must be >= "
                f"schedule.latency_min_s={self.latency_min_s}"
            )

    @classmethod
    def from_mapping(cls, values: Mapping) -> ScheduleConfig:
        """From a dict/DictConfig section; an unknown key is an error naming it."""
        return section_dataclass(
            cls,
            values,
            "schedule",
            lambda k, v: bool(v) if isinstance(getattr(cls, k), bool) else float(v),
        )


@dataclass
class TargetsConfig:
    """Paired-target extraction with the frozen teacher (docs/architecture.md sec. 4)."""

    # the reference A_k^ref the corrections are relative to: the learned agnostic mode | a
    # measured-zero query | the teacher conditioned on the wrench history at t_k, the chunk the
    # Temporal Teacher executes (a2c2)
    reference: str = value("agnostic", OneOf(("agnostic", "zero_wrench", "conditioned")))
    # P(cond) - P(ref) | P(demonstrated) - P(ref)
    force_target: str = value("teacher", OneOf(("teacher", "demo")))
    schedule_seed: int = value(0, SEED)
    batch_size: int = value(128, AT_LEAST_ONE)  # correction samples per batched teacher call


@dataclass(frozen=True)
class StudentConfig:
    d_model: int = 64
    n_heads: int = 4
    n_layers: int = 2  # SelfAttentionBlocks of Phi
    context_tokens: int = 4  # Z_ctx tokens read out of the pooled prefix
    K: int = 5  # correction steps predicted per query
    # separate (W_force + W_delay, two passes) | single (one head on dF + dD)
    heads: str = "separate"
    # false: the force token is masked in its pass, a head blind to the wrench (a2c2)
    force_input: bool = True
    tcn_channels: int = 32
    tcn_kernel_size: int = 3
    tcn_dilations: tuple[int, ...] = (1, 2, 4)
    dropout: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "tcn_dilations", tuple(int(d) for d in self.tcn_dilations))
        if self.heads not in HEADS:
            raise ValueError(f"student.heads={self.heads!r} is not one of {HEADS}")
        if not self.force_input and self.heads != "single":
            raise ValueError(
                "student.force_input=false makes one head that never reads the wrench: set "
                "student.heads=single"
            )
        for name in (
            "d_model",
            "n_heads",
            "n_layers",
            "context_tokens",
            "K",
            "tcn_channels",
            "tcn_kernel_size",
        ):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"student.{name} must be >= 1, got {getattr(self, name)}")
        if self.d_model % self.n_heads:
            raise ValueError(
                f"student.d_model={self.d_model} is not divisible by student.n_heads={self.n_heads}"
            )
        if not self.tcn_dilations or min(self.tcn_dilations) < 1:
            raise ValueError(
                f"student.tcn_dilations must be positive integers, got {self.tcn_dilations}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"student.dropout must be in [0, 1), got {self.dropout}")

    @classmethod
    def from_mapping(cls, values: Mapping) -> StudentConfig:
        """From a dict/DictConfig section; an unknown key is an error naming it."""
        return section_dataclass(
            cls, values, "student", lambda k, v: tuple(v) if k == "tcn_dilations" else v
        )


@dataclass
class DistillConfig:
    """The stage-3 objective: sum_j w_j [l(dF_hat, dF) + lambda_delay l(dD_hat, dD)],
    w_j ~ beta^(j-1)."""

    beta: float = value(0.7, Range(0, 1, low_open=True))
    lambda_delay: float = value(1.0, NON_NEGATIVE)
    # corrections | full_action (student predicts P(cond) + Gamma directly)
    prediction: str = value("corrections", OneOf(("corrections", "full_action")))


@dataclass
class TrainerConfig:
    accelerator: str = value("cpu", OneOf(ACCELERATORS))
    devices: int = value(1, AT_LEAST_ONE)  # per node; > 1 (or num_nodes > 1) trains data-parallel
    # Lightning's strategy (auto: one device)
    strategy: str = value("auto", OneOf(("auto", "ddp", "ddp_spawn")))
    num_nodes: int = value(1, AT_LEAST_ONE)
    precision: str = value("32-true", OneOf(PRECISIONS))
    log_every_n_steps: int = value(10, AT_LEAST_ONE)
    progress_bar: bool = value(True, ANY)
    # validation batches used for sampled open-loop action error
    eval_batches: int = value(4, NON_NEGATIVE)
    # torch CPU threads for training (0 = torch's default); 1 avoids contention
    threads: int = value(0, NON_NEGATIVE)
    # last.ckpt every N training steps (and after every validation), so a kill loses at most N
    # steps; 0: only after validations. The interval never changes what is trained (a resumed run
    # equals an uninterrupted one).
    checkpoint_every_steps: int = value(50, NON_NEGATIVE)
    # checkpoints/step-<S>.ckpt every N training steps, kept (the rollout curve and the choice of
    # a checkpoint by rollouts read them: fdl.analysis.rollout_curve); 0: none
    snapshot_every_steps: int = value(0, NON_NEGATIVE)


STALE_REFERENCE_RULES = ("extrapolate", "clamp", "reference_alone", "hold")
# the latency diagnosis' oracles (fdl.deploy.oracle): which corrections are the true ones
ORACLES = ("force", "delay", "both", "observe")


@dataclass
class DeployConfig:
    """Asynchronous deployment and evaluation in the simulator (fdl.deploy.loop,
    fdl.evaluate). Simulated time."""

    # which checkpoint of each run is deployed
    checkpoint: str = value("last", OneOf(("last", "best")))
    # teacher forward pass (paper: 189.7 ms), simulated
    reference_latency_s: float = value(0.19, NON_NEGATIVE)
    # direct-chunk baselines (null: reference)
    direct_latency_s: float | None = value(None, OrNone(NON_NEGATIVE))
    # std of a seeded normal jitter per teacher query
    latency_jitter_s: float = value(0.0, NON_NEGATIVE)
    # added to every teacher query (latency study)
    additional_latency_s: float = value(0.0, NON_NEGATIVE)
    # minimum time between teacher query starts (0: when ready)
    reference_period_s: float = value(0.0, NON_NEGATIVE)
    student_hz: float = value(100.0, POSITIVE)  # student query rate (must divide data.control_hz)
    # student forward pass (paper: 2.43 ms), simulated
    student_latency_s: float = value(0.0024, NON_NEGATIVE)
    # What runs the student's network: torch (its fused inference path) | onnx (onnxruntime on
    # student_onnx, the file `fdl export student RUN --onnx PATH` writes from the deployed run;
    # fdl.deploy.onnx_student)
    student_backend: str = value("torch", OneOf(STUDENT_BACKENDS))
    # read only with student_backend = onnx, which needs it
    student_onnx: str | None = value(None, OrNone(Text()))
    # Executor bounds per arm in physical units (fdl.deploy.executor, Clipping): each of dF_hat and
    # dD_hat, then the total of every variant that composes corrections (one bound for all of them).
    clip_translation_mm: float = value(30.0, POSITIVE)
    clip_rotation_deg: float = value(2.0, POSITIVE)
    clip_total_translation_mm: float = value(30.0, POSITIVE)
    clip_total_rotation_deg: float = value(2.0, POSITIVE)
    # What the executor does with a student query whose reference is older than the student's
    # trained cache ages (the max recorded in its checkpoint):
    # extrapolate | clamp | reference_alone | hold (fdl.deploy.executor).
    stale_reference: str = value("extrapolate", OneOf(STALE_REFERENCE_RULES))
    # The delay correction's age limit (docs/evaluation.md, "The executor"): a student query whose
    # reference is older than delay_correction_max_age_s executes no delay correction (the force
    # correction stays), with a linear fade over the delay_correction_fade_s before it; null: no
    # limit. Applies to the separate corrections (prediction corrections). 0.4 s: about the oldest
    # age of the nominal deployment (2 x 0.19 s + a chunk step), chosen on validation seeds.
    delay_correction_max_age_s: float | None = value(0.4, OrNone(POSITIVE))
    delay_correction_fade_s: float = value(0.0, NON_NEGATIVE)
    # A diagnostic of the latency study (fdl.deploy.oracle): the corrections named are the true
    # ones, computed live (force | delay | both; observe: none, both kept beside the student's;
    # ForceDelta and its execution ablations), its trials labelled <method>:oracle_<which> and
    # recorded nowhere; null: the student's.
    oracle: str | None = value(None, OrNone(OneOf(ORACLES)))
    # Real-time chunking (method rtc, fdl.methods.rtc.guidance): the guidance weight clip beta and
    # the soft mask over the overlap, the authors' defaults (5, exp); rtc_latency_factor scales its
    # simulated latency by a guided query's cost over a plain one's, measured by `fdl bench deploy`
    # (rtc_latency_factor) on this machine.
    rtc_max_guidance: float = value(5.0, NON_NEGATIVE)
    rtc_mask: str = value("exp", OneOf(("exp", "linear", "hard")))
    rtc_latency_factor: float = value(2.2, Range(1.0))
    # ImplicitRDP (method implicit_rdp, fdl.methods.implicit_rdp.regeneration): its simulated
    # latency is this ratio of reference_latency_s (the paper's measured 12.86 ms against the
    # reference action's 189.7 ms: 13 ms at 0.19 s), a new chunk (fresh images and state) every
    # chunk_period_s, in between the chunk re-generated every regen_every_ticks control ticks
    # whenever the serial inference process is free (at 13 ms: every 2nd tick, 50 Hz)
    # 12.86 / 189.7
    implicit_rdp_latency_ratio: float = value(0.0678, Range(0.0, 1.0, low_open=True))
    implicit_rdp_chunk_period_s: float = value(0.2, POSITIVE)
    implicit_rdp_regen_every_ticks: int = value(1, AT_LEAST_ONE)
    # The simulator's approach guard (sim.controller.SafetyLimits) in evaluation: caps a command's
    # approach speed near surfaces. null: as the demonstrations were collected
    # (data.approach_guard); rollouts.deployed_approach_guard
    approach_guard: bool | None = value(None, OrNone(OneOf((True, False))))
    # an episode succeeds once success has held this long
    hold_success_s: float = value(0.3, NON_NEGATIVE)
    time_limit_s: float | None = value(None, OrNone(POSITIVE))  # null: the task's own time limit
    # evaluation env variant (null: task.variant; unseen)
    env_variant: str | None = value(None, OrNone(Name()))
    trials: int = value(20, AT_LEAST_ONE)  # trials per method and task
    # trials of a method stepped in lockstep per process, the networks batched across them (1: one
    # trial at a time, the unbatched path); a width is part of the result: other widths give other
    # trials of the same distribution (docs/reproducibility.md)
    batch: int = value(16, AT_LEAST_ONE)
    # trial i of task TASKS[n] runs seed seed_base + 1000 n + i (+ the split's)
    seed_base: int = value(100000, SEED)
    # which disjoint set of evaluation seeds: test (every table of record) or validation (+50000:
    # sweeps, defaults, checkpoint and demo choices), fdl.evaluate.rollouts.eval_seeds
    seed_split: str = value("test", OneOf(("test", "validation")))
    # resamples of the 95% bootstrap confidence intervals
    bootstrap_samples: int = value(2000, AT_LEAST_ONE)
    confidence: float = value(0.95, OPEN_UNIT)
    bootstrap_seed: int = value(0, SEED)
    # additional latencies
    latency_study_s: list[float] = value([0.0, 0.05, 0.1, 0.2], NON_NEGATIVE)
    # true contact force marking contact onset/release in plots
    contact_threshold_n: float = value(1.0, POSITIVE)


@dataclass
class RealtimeConfig:
    """The wall-clock runtime (fdl.runtime, `fdl deploy realtime`): the control loop on the
    machine's clock at data.control_hz, the teacher in its own process, the robot behind
    fdl.runtime.robot. Evaluation only."""

    # how long a run commands the robot (null: one episode)
    seconds: float | None = value(None, OrNone(POSITIVE))
    # the teacher server holds every reply until this long after its query arrived (0.19: the
    # paper's latency on a machine that computes faster; 0: as fast as the teacher runs)
    reference_delay_s: float = value(0.0, NON_NEGATIVE)
    # a control tick starts this long after the robot's state tick
    tick_phase_ms: float = value(1.0, POSITIVE)
    # a tick's command must reach the robot this long after the state tick (the simulated robot
    # applies its latest command then); a later one is a missed deadline, and the robot keeps the
    # previous command for that tick
    command_deadline_ms: float = value(5.0, POSITIVE)
    # this many missed deadlines in a row stop the robot
    watchdog_missed_ticks: int = value(10, AT_LEAST_ONE)
    # a teacher query unanswered this long stops the robot
    teacher_timeout_s: float = value(2.0, POSITIVE)
    # the teacher server and the robot must be ready within this
    startup_timeout_s: float = value(120.0, POSITIVE)
    # null: a teacher server process of the run's own; tcp://host:port: one started with
    # `fdl deploy teacher-server`
    teacher_endpoint: str | None = value(None, OrNone(Text()))
    # the public key file (DIR/teacher-server.key of `fdl deploy keys DIR`) a remote server must
    # hold the secret of; needed for any endpoint that is not loopback (fdl.runtime.endpoints)
    teacher_server_key: str | None = value(None, OrNone(Text()))
    teacher_threads: int = value(1, AT_LEAST_ONE)  # torch threads of the run's own teacher server
    # where the teacher's networks run (cpu, cuda, cuda:1): the run's own server, and
    # `fdl deploy teacher-server`
    teacher_device: str = value("cpu", Text())
    # SCHED_FIFO priority (1-99) of the control loop and the simulated robot, as a robot's control
    # loop runs; the teacher keeps the normal scheduler. null: the normal scheduler for all
    # (needs no privilege)
    control_priority: int | None = value(None, OrNone(Range(1, 99)))


@dataclass
class Config:
    run: RunConfig = field(default_factory=RunConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    adapter: AdapterConfig = field(default_factory=AdapterConfig)
    stage1: OptimConfig = field(default_factory=OptimConfig)
    stage2: OptimConfig = field(
        default_factory=lambda: OptimConfig(
            lr=1e-3, weight_decay=0.0, warmup_steps=50, max_steps=1000
        )
    )
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    targets: TargetsConfig = field(default_factory=TargetsConfig)
    student: StudentConfig = field(default_factory=StudentConfig)
    distill: DistillConfig = field(default_factory=DistillConfig)
    stage3: OptimConfig = field(default_factory=lambda: OptimConfig(lr=1e-3))
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    deploy: DeployConfig = field(default_factory=DeployConfig)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)


def rule_of(key: str):
    """The rule (fdl.config.checks) of a dotted run-config key,
    e.g. rule_of("distill.beta") -> Range(0, 1, ...); None for a key of a section that validates
    itself (StudentConfig, ScheduleConfig: their __post_init__); a key the schema does not hold is a
    KeyError naming it."""
    section = Config
    *path, name = key.split(".")
    for part in path:
        fields = {f.name: f for f in dataclasses.fields(section)}
        if part not in fields or not dataclasses.is_dataclass(fields[part].default_factory()):
            raise KeyError(f"{key!r} is not a key of the run config")
        section = type(fields[part].default_factory())
    fields = {f.name: f for f in dataclasses.fields(section)}
    if name not in fields:
        raise KeyError(f"{key!r} is not a key of the run config")
    return fields[name].metadata.get(RULE)


# Keys the schema renamed: (stored key, key now, factor). A stored config (a checkpoint's
# hyper-parameters) that holds a stored key loads with its value carried over, so
# finished runs keep loading.
RENAMED_KEYS = (("realtime.reference_delay_ms", "realtime.reference_delay_s", 0.001),)


def carry_renamed(stored: dict) -> dict:
    """A stored config (a plain dict, changed in place and returned) with every key of RENAMED_KEYS
    under its present name."""
    for old, new, factor in RENAMED_KEYS:
        (section, old_name), (_, new_name) = old.split("."), new.split(".")
        values = stored.get(section)
        if isinstance(values, dict) and old_name in values:
            value = values.pop(old_name)
            values.setdefault(new_name, None if value is None else value * factor)
    return stored
