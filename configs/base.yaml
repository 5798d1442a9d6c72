# The complete default run (the `small` profile's scale on usb_insertion).
# Every key is declared, typed, documented and given its default in fdl/config/schema.py; this file states
# the same values (tests/test_config.py checks that they agree). Overlays change a few.
run:
  profile: small
  teacher: full          # full | forcevla | no_force_vla (stage-1 teacher family)
  variant: full          # method variant of docs/architecture.md sec. 6 (names the stage-3 run)
  root: runs
  seed: 0
task:
  name: usb_insertion
  variant: default
data:
  root: data
  episodes: 60
  collect_workers: 2
  collect_seed: 0
  val_fraction: 0.2
  split_seed: 0
  cameras: null           # the task's cameras: external + every arm's wrist (two arms: three cameras)
  image_size: 64
  approach_guard: true    # the controller's approach guard while the experts demonstrate (false: `-unguarded` data and runs)
  image_hz: 30.0
  control_hz: 100.0
  force_history_s: 0.1
  batch_size: 32
  num_workers: 0
  augment_shift_px: 0        # random shift of training images, px (stages 1-2; 0: off)
model:
  d_model: 96
  n_heads: 4
  vision_channels: [16, 32, 64]
  vision_tokens: 16
  prefix_layers: 2
  expert_layers: 2
  dropout: 0.0
  force_encoder: tcn     # tcn | instant | none
  force_signal: wrench   # wrench | joint_torque (J(q)^T w, TA-VLA)
  torque_head: false     # TA-VLA's auxiliary future-torque head
  torque_loss_weight: 1.0
  tcn:
    channels: 32
    kernel_size: 3
    dilations: [1, 2, 4]
  horizon: 50
  max_instruction_tokens: 16
  architecture: teacher  # teacher | implicit_rdp (the ImplicitRDP baseline's slow-fast policy)
  implicit_rdp:          # its virtual-target regularization: loss weight, impedance stiffness (the controller's K)
    virtual_target_weight: 1.0
    stiffness_translation: 800.0   # N/m
    stiffness_rotation: 40.0       # N*m/rad
flow:
  beta_a: 1.5
  beta_b: 1.0
  tau_min: 0.001
  sample_steps: 10
adapter:
  rank: 8
stage1:
  lr: 3.0e-4
  weight_decay: 1.0e-4
  warmup_steps: 100
  max_steps: 3000
  grad_clip: 1.0
  val_every_steps: 250
  ema_decay: 0.0              # EMA of the weights, deployed (0: off)
stage2:
  lr: 1.0e-3
  weight_decay: 0.0
  warmup_steps: 50
  max_steps: 1000
  grad_clip: 1.0
  val_every_steps: 250
  ema_decay: 0.0              # EMA of the weights, deployed (0: off)
trainer:
  accelerator: cpu
  devices: 1
  strategy: auto         # Lightning strategy: auto | ddp | ddp_spawn (data-parallel over devices x num_nodes)
  num_nodes: 1
  precision: 32-true
  log_every_n_steps: 10
  progress_bar: true
  eval_batches: 4
  threads: 0             # torch CPU threads (0 = torch default)
  checkpoint_every_steps: 50  # last.ckpt every N steps and after every validation (0: after validations only)
  snapshot_every_steps: 0  # checkpoints/step-<S>.ckpt every N steps, kept (rollout curves; 0: none)
schedule:                # asynchronous schedule replay (docs/architecture.md sec. 5)
  period_min_s: 0.15
  period_max_s: 0.40
  latency_mean_s: 0.19   # the paper's reference forward pass (189.7 ms)
  latency_jitter_s: 0.02
  latency_min_s: 0.05
  latency_extra_max_s: 0.0  # + U(0, max) s per query to cover deployment's cache ages (0: the paper's schedule)
  serial: true
  correction_hz: 100.0
  current_only: false    # true = no_schedule_replay
targets:
  reference: agnostic    # agnostic | zero_wrench | conditioned (the teacher on F_k: a2c2)
  force_target: teacher  # teacher | demo
  schedule_seed: 0
  batch_size: 128
student:
  d_model: 64
  n_heads: 4
  n_layers: 2
  context_tokens: 4
  K: 5
  heads: separate        # separate | single
  force_input: true      # false: the one head never reads the wrench (student.heads=single; a2c2)
  tcn_channels: 32
  tcn_kernel_size: 3
  tcn_dilations: [1, 2, 4]
  dropout: 0.0
distill:
  beta: 0.7
  lambda_delay: 1.0
  prediction: corrections  # corrections | full_action
stage3:
  lr: 1.0e-3
  weight_decay: 1.0e-4
  warmup_steps: 100
  max_steps: 3000
  grad_clip: 1.0
  val_every_steps: 250
  ema_decay: 0.0              # EMA of the weights, deployed (0: off)
deploy:                  # asynchronous deployment + evaluation in the simulator (simulated latencies)
  checkpoint: last       # last | best
  reference_latency_s: 0.19   # teacher forward pass (paper 189.7 ms)
  direct_latency_s: null      # direct-chunk baselines (null: reference_latency_s)
  latency_jitter_s: 0.0
  additional_latency_s: 0.0   # latency-sensitivity study
  reference_period_s: 0.0     # 0: a teacher query starts on the first frame after the previous is ready
  student_hz: 100.0
  student_latency_s: 0.0024   # paper 2.43 ms
  student_backend: torch      # what runs the student: torch (fused path) | onnx (onnxruntime on student_onnx)
  student_onnx: null          # the file `fdl export student RUN --onnx PATH` writes (student_backend: onnx)
  # executor bounds per arm, physical units: each correction (dF_hat, dD_hat), then the total of every variant
  # (fdl.deploy.executor "Clipping"); from the small-profile usb_insertion targets: 99.9th percentile 2.8 mm for
  # dF, 25.6 mm / 0.18 deg for dD and the total (max 34 mm / 0.29 deg), so only outliers are clipped
  clip_translation_mm: 30.0
  clip_rotation_deg: 2.0
  clip_total_translation_mm: 30.0
  clip_total_rotation_deg: 2.0
  stale_reference: extrapolate  # student queries older than the trained cache ages: extrapolate | clamp | reference_alone | hold
  delay_correction_max_age_s: 0.4  # older student queries execute no delay correction (null: no limit; docs/evaluation.md)
  delay_correction_fade_s: 0.0  # the delay correction fades linearly to 0 over this span before the limit
  oracle: null                  # a diagnostic: force | delay | both corrections true, computed live (fdl.deploy.oracle)
  rtc_max_guidance: 5.0   # real-time chunking (method rtc): guidance weight clip (authors: 5)
  rtc_mask: exp           # soft mask over the overlap: exp (authors) | linear | hard
  rtc_latency_factor: 2.2 # a guided query's cost over a plain one's (fdl bench deploy: 2.2 here)
  implicit_rdp_latency_ratio: 0.0678   # ImplicitRDP's latency / reference_latency_s (paper 12.86 / 189.7 ms)
  implicit_rdp_chunk_period_s: 0.2     # a new chunk (images, state) this often
  implicit_rdp_regen_every_ticks: 1    # re-generation within the chunk: every N ticks the serial process is free
  approach_guard: null    # the approach guard in evaluation; null: as the data was collected (data.approach_guard)
  hold_success_s: 0.3
  time_limit_s: null          # null: the task's time limit
  env_variant: null           # null: task.variant; unseen: generalization (Table V)
  trials: 20
  batch: 16                   # trials stepped in lockstep, networks batched (1: unbatched); same outcomes
  seed_base: 100000           # seeds seed_base + 1000 * task index + trial: disjoint from training seeds
  seed_split: test            # test: tables of record; validation (seeds + 50000): sweeps, defaults, choices
  bootstrap_samples: 2000
  confidence: 0.95
  bootstrap_seed: 0
  latency_study_s: [0.0, 0.05, 0.1, 0.2]
  contact_threshold_n: 1.0
realtime:                # the wall-clock runtime (`fdl deploy realtime`, fdl.runtime); evaluation only
  seconds: null          # how long a run commands the robot (null: one episode, until it ends)
  reference_delay_s: 0.0      # teacher replies held until this long after the query (0.19: the paper's latency)
  tick_phase_ms: 1.0          # a control tick starts this long after the robot's state tick
  command_deadline_ms: 5.0    # a tick's command must reach the robot by then (else: a missed deadline)
  watchdog_missed_ticks: 10   # missed deadlines in a row that stop the robot
  teacher_timeout_s: 2.0      # an unanswered teacher query this old stops the robot
  startup_timeout_s: 120.0    # the teacher server and the robot must be ready within this
  teacher_endpoint: null      # null: the run's own teacher server process; tcp://host:port: `fdl deploy teacher-server`
  teacher_server_key: null    # DIR/teacher-server.key of `fdl deploy keys DIR`: pinned; needed off loopback
  teacher_threads: 1          # torch threads of the run's own teacher server
  teacher_device: cpu         # where the teacher's networks run (cuda on a GPU host), the run's own server too
  control_priority: null      # SCHED_FIFO priority of the control loop and the robot (null: normal scheduling)
