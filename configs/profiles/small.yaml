# The tables' profile: the values of base.yaml, stated explicitly, and the recipe below.
run: {profile: small}
data: {episodes: 60, image_size: 64, batch_size: 32}
model: {d_model: 96, prefix_layers: 2, expert_layers: 2}
# 6,000 stage-1 steps with the weight average: chosen on the validation seeds (docs/training.md, "The recipe at
# the small profile"); the Temporal Teacher's validation success at 3,000 steps was half of it
stage1: {max_steps: 6000, ema_decay: 0.999}
stage2: {max_steps: 1000}
# Target extraction runs the teacher twice per correction sample; on 2 CPU cores a 25 Hz correction
# grid (every 4th control tick) keeps it to minutes. The paper profile uses the full 100 Hz grid.
schedule: {correction_hz: 25.0}
