# Force target from the demonstration: dF_j = P(A*(t_j) rel. S_t) - P(ref_{t|k,j}). Retrains stage 3.
run: {variant: demo_target}
targets: {force_target: demo}
