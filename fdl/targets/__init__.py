"""Paired correction targets (DESIGN.md sec. 4): the equations in `paired`, offline extraction in `extract`."""
