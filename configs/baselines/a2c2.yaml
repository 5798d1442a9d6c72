# A2C2 (arXiv 2509.23224): a correction head that never reads force, on the frozen Temporal Teacher's chunks
# (the reference is the teacher conditioned on F_k), trained on the residual to the demonstrated action at each
# executed step: one head (student.force_input=false) on the demonstration-derived total. Retrains stage 3.
run: {variant: a2c2}
targets: {reference: conditioned, force_target: demo}
student: {heads: single, force_input: false}
