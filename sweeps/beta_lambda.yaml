# Optuna study over the stage-3 distillation weights (paper Eq. 13):
#   L = sum_j w_j [l(dF_hat_j, dF_j) + lambda_delay l(dD_hat_j, dD_j)],  w_j ~ beta^(j-1)
#
#   fdl sweep sweeps/beta_lambda.yaml smoke tasks/usb_insertion [key=value...] [--trials N] [--storage URL]
#   make sweep PROFILE=smoke TASK=usb_insertion [TRIALS=N] [ARGS="run.root=/tmp/runs"]
#
# Every key is checked (fdl/sweeps.py): a typo is an error naming the key. Each trial trains stage 3
# as its own run (run.variant = sweep-<name>-t<trial>); all trials share the upstream stage-1/2 runs
# and the extracted targets.
name: beta_lambda
direction: minimize          # minimize for val_loss, maximize for sim_success
objective: val_loss          # val_loss: stage-3 validation error, fast | sim_success: simulator success on sim_seeds, slow
                             # (val_loss = mean unexplained target variance 1 - FVE over the force and delay heads,
                             #  val/unexplained: the training loss val/loss is scaled by the searched weights)
sim_seeds: [0, 1, 2, 3, 4]   # sim_success: trial indices into the evaluation seeds (disjoint from training seeds)
n_trials: 24                 # finished (complete or pruned) trials the study reaches; a rerun continues up to it
storage: null                # null: sqlite:///<run.root>/sweeps/<name>-<task>-<profile>/study.db; or any Optuna
                             # storage URL shared by several machines (postgresql://user@host/db, mysql+pymysql://...)
space:                       # run-config keys -> distributions (uniform, log_uniform, int_uniform, categorical)
  distill.beta: {distribution: uniform, low: 0.05, high: 1.0}          # must stay in (0, 1]
  distill.lambda_delay: {distribution: log_uniform, low: 0.1, high: 10.0}
sampler: {type: tpe, seed: 0, n_startup_trials: 8, multivariate: true}
pruner:                      # steps are stage-3 training steps (a report at every validation, stage3.val_every_steps)
  type: median
  n_startup_trials: 3        # trials that finish before any pruning
  n_warmup_steps: 0          # training steps of a trial before it can be pruned
  interval_steps: 1
base:                        # applied to every trial before the command line's overlays and overrides
  overlays: []
  overrides: []
best_overlay: null           # null: <sweep dir>/best.yaml (an overlay for `fdl train stage3 ... best.yaml`)
