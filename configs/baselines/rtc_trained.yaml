# Training-time real-time chunking (arXiv 2512.05964): the Temporal Teacher trained to continue a committed prefix
# of the schedule's delays, deployed on the previous chunk's committed steps without guidance (fdl.methods.rtc_trained).
run: {teacher: rtc_trained, variant: rtc_trained}
model: {architecture: rtc_trained}
