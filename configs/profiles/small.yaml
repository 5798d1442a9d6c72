# The tables' profile: the values of base.yaml, stated explicitly, and the recipe below.
run: {profile: small}
data: {episodes: 60, image_size: 64, batch_size: 32}
model: {d_model: 96, prefix_layers: 2, expert_layers: 2}
# 6,000 stage-1 steps with the weight average: chosen on the validation seeds (docs/training.md, "The recipe at
# the small profile"); the Temporal Teacher's validation success at 3,000 steps was half of it
stage1: {max_steps: 6000, ema_decay: 0.999}
stage2: {max_steps: 1000}
# The student is queried at 100 Hz and trained on the same 100 Hz grid (the paper's): chosen on the
# validation seeds over a 25 Hz grid (docs/training.md, "The recipe at the small profile")
schedule: {correction_hz: 100.0}
