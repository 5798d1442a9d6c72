"""The conventions every layer shares (docs/architecture.md sec. 3): vector layout, rotations,
normalization, time."""
