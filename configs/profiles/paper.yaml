# The paper's scale: 200 demonstrations per task, H = 50, on one GPU.
run: {profile: paper}
data: {episodes: 200, image_size: 96, batch_size: 64, num_workers: 4}
model: {d_model: 256, n_heads: 8, vision_channels: [32, 64, 128], prefix_layers: 4, expert_layers: 4}
stage1: {max_steps: 30000, val_every_steps: 1000}
stage2: {max_steps: 5000, val_every_steps: 500}
trainer: {accelerator: auto, precision: 16-mixed}
