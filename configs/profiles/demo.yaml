# `make demo`'s scale: the small profile with shorter training, so that the whole pipeline (collection, the
# three stages, 3 methods x 20 trials) fits 15 minutes on 2 CPU cores (README "The two commands").
run: {profile: demo}
data: {episodes: 60, image_size: 64, batch_size: 32}
model: {d_model: 96, prefix_layers: 2, expert_layers: 2}
stage1: {max_steps: 1800}
stage2: {max_steps: 1000}
stage3: {max_steps: 2000}
schedule: {correction_hz: 25.0}
