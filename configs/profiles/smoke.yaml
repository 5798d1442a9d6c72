# Minutes on 2 CPU cores: proves the wiring, not results (tests and `make demo`).
run: {profile: smoke}
data: {episodes: 6, image_size: 32, batch_size: 8}
model: {d_model: 32, n_heads: 2, vision_channels: [8, 16], vision_tokens: 4, prefix_layers: 1, expert_layers: 1,
        tcn: {channels: 16}}
stage1: {max_steps: 60, warmup_steps: 10, val_every_steps: 30}
stage2: {max_steps: 30, warmup_steps: 5, val_every_steps: 15}
trainer: {eval_batches: 1}
schedule: {correction_hz: 50.0}
student: {d_model: 32, n_heads: 2, n_layers: 1, tcn_channels: 16}
stage3: {max_steps: 60, warmup_steps: 10, val_every_steps: 30}
