# One head trained on the summed target dF + dD (one pass, force token visible). Retrains stage 3.
run: {variant: single_head}
student: {heads: single}
