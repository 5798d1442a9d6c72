# ImplicitRDP (arXiv 2512.10946): slow visual tokens and a fast causal force-token sequence in one flow policy,
# virtual-target regularization, re-generated within the chunk at deployment (fdl.methods.implicit_rdp.slow_fast).
run: {teacher: implicit_rdp, variant: implicit_rdp}
model: {architecture: implicit_rdp}
