# The student predicts the teacher's pose action P(cond) + Gamma directly (same inputs and schedule).
run: {variant: full_action}
student: {heads: single}
distill: {prediction: full_action}
