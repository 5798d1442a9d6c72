# pi0.5-like teacher without any force input.
run: {teacher: no_force_vla, variant: no_force_vla}
model: {force_encoder: none}
