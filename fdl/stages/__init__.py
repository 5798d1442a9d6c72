"""One LightningModule per training stage: stage1 (teacher), stage2 (force-agnostic mode),
stage3 (student)."""
