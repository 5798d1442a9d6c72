"""Paired correction targets (docs/architecture.md sec. 4): the equations in `paired`, offline
extraction in `extract`."""
