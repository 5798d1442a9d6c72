"""The structured schema of a run: every key, its type and its default (configs/base.yaml mirrors it).

OmegaConf validates every overlay and command-line override against these dataclasses, so a typo
or a wrong type is an error naming the key, never a silently ignored setting.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from omegaconf import MISSING

from fdl.data.schedule import ScheduleConfig
from fdl.models.student import StudentConfig


@dataclass
class RunConfig:
    profile: str = MISSING  # smoke | small | paper (set by the profile overlay)
    teacher: str = "full"  # which stage-1 teacher: full | forcevla | no_force_vla
    variant: str = "full"  # method variant (DESIGN.md sec. 6), names the stage-3 run
    root: str = "runs"
    seed: int = 0


@dataclass
class TaskConfig:
    name: str = "usb_insertion"
    variant: str = "default"


@dataclass
class DataConfig:
    root: str = "data"
    episodes: int = 50  # demonstrations to collect and train on
    collect_workers: int = 2
    collect_seed: int = 0
    val_fraction: float = 0.2
    split_seed: int = 0
    cameras: list[str] = field(default_factory=lambda: ["external", "a0_wrist"])
    image_size: int = 96
    image_hz: float = 30.0
    control_hz: float = 100.0
    force_history_s: float = 0.1  # T_F
    batch_size: int = 32
    num_workers: int = 0


@dataclass
class TCNConfig:
    channels: int = 32
    kernel_size: int = 3
    dilations: list[int] = field(default_factory=lambda: [1, 2, 4])


@dataclass
class ModelConfig:
    d_model: int = 128
    n_heads: int = 4
    vision_channels: list[int] = field(default_factory=lambda: [16, 32, 64])
    vision_tokens: int = 16  # spatial tokens per camera (a square number)
    prefix_layers: int = 2
    expert_layers: int = 2
    dropout: float = 0.0
    force_encoder: str = "tcn"  # tcn | instant | none
    tcn: TCNConfig = field(default_factory=TCNConfig)
    horizon: int = 50  # H
    max_instruction_tokens: int = 16


@dataclass
class FlowConfig:
    beta_a: float = 1.5
    beta_b: float = 1.0
    tau_min: float = 0.001
    sample_steps: int = 10


@dataclass
class AdapterConfig:
    rank: int = 8  # rho


@dataclass
class OptimConfig:
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    max_steps: int = 2000
    grad_clip: float = 1.0
    val_every_steps: int = 250


@dataclass
class TargetsConfig:
    """Paired-target extraction with the frozen teacher (DESIGN.md sec. 4)."""

    reference: str = "agnostic"  # agnostic (learned mode) | zero_wrench (measured-zero query, no stage 2)
    force_target: str = "teacher"  # teacher (P(cond) - P(ref)) | demo (P(demonstrated) - P(ref))
    schedule_seed: int = 0
    batch_size: int = 128  # correction samples per batched teacher call


@dataclass
class DistillConfig:
    """The stage-3 objective: sum_j w_j [l(dF_hat, dF) + lambda_delay l(dD_hat, dD)], w_j ~ beta^(j-1)."""

    beta: float = 0.7
    lambda_delay: float = 1.0
    prediction: str = "corrections"  # corrections | full_action (student predicts P(cond) + Gamma directly)


@dataclass
class TrainerConfig:
    accelerator: str = "cpu"
    devices: int = 1
    precision: str = "32-true"
    log_every_n_steps: int = 10
    progress_bar: bool = True
    eval_batches: int = 4  # validation batches used for sampled open-loop action error
    threads: int = 0  # torch CPU threads for training (0 = torch's default); 1 avoids contention on shared cores


@dataclass
class DeployConfig:
    """Asynchronous deployment and evaluation in the simulator (fdl.deploy.agent, fdl.evaluate). Simulated time."""

    checkpoint: str = "last"  # last | best: which checkpoint of each run is deployed
    reference_latency_s: float = 0.19  # teacher forward pass (paper: 189.7 ms), simulated
    direct_latency_s: float | None = None  # direct-chunk baselines' teacher latency (null: reference_latency_s)
    latency_jitter_s: float = 0.0  # std of a seeded normal jitter per teacher query
    additional_latency_s: float = 0.0  # added to every teacher query (latency-sensitivity study)
    reference_period_s: float = 0.0  # minimum time between teacher query starts (0: when the previous is ready)
    student_hz: float = 100.0  # student query rate (must divide data.control_hz)
    student_latency_s: float = 0.0024  # student forward pass (paper: 2.43 ms), simulated
    # Executor bounds per arm in physical units (fdl.deploy.executor, Clipping): each of dF_hat and dD_hat, then the
    # total of every variant; above the largest smoke target (99.9th percentile 110 mm, 0.94 deg; dD carries Gamma).
    clip_translation_mm: float = 150.0
    clip_rotation_deg: float = 5.0
    clip_total_translation_mm: float = 150.0
    clip_total_rotation_deg: float = 5.0
    hold_success_s: float = 0.3  # an episode succeeds once success has held this long
    time_limit_s: float | None = None  # null: the task's own time limit
    env_variant: str | None = None  # task variant of the evaluation env (null: task.variant; unseen: Table V)
    trials: int = 20  # trials per method and task
    seed_base: int = 100000  # trial i of task TASKS[n] runs seed seed_base + 1000 n + i (disjoint from training)
    bootstrap_samples: int = 2000  # resamples of the 95% bootstrap confidence intervals
    confidence: float = 0.95
    bootstrap_seed: int = 0
    latency_study_s: list[float] = field(default_factory=lambda: [0.0, 0.05, 0.1, 0.2])  # additional latencies
    contact_threshold_n: float = 1.0  # true contact force marking contact onset/release in the trace plot


@dataclass
class Config:
    run: RunConfig = field(default_factory=RunConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    adapter: AdapterConfig = field(default_factory=AdapterConfig)
    stage1: OptimConfig = field(default_factory=OptimConfig)
    stage2: OptimConfig = field(default_factory=lambda: OptimConfig(lr=1e-3, max_steps=1000))
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    targets: TargetsConfig = field(default_factory=TargetsConfig)
    student: StudentConfig = field(default_factory=StudentConfig)
    distill: DistillConfig = field(default_factory=DistillConfig)
    stage3: OptimConfig = field(default_factory=lambda: OptimConfig(lr=1e-3, max_steps=3000))
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    deploy: DeployConfig = field(default_factory=DeployConfig)
