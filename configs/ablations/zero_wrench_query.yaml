# A measured-zero wrench replaces the learned agnostic mode for reference generation AND targets
# (no stage 2 needed). Retrains stage 3.
run: {variant: zero_wrench_query}
targets: {reference: zero_wrench}
