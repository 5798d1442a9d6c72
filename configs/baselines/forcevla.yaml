# ForceVLA-style teacher: an instantaneous embedding of the latest wrench sample instead of the TCN.
run: {teacher: forcevla, variant: forcevla}
model: {force_encoder: instant}
