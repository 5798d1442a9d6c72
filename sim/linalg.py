"""np.linalg.inv and np.linalg.solve for the per-tick arithmetic: numpy's own LAPACK gufuncs under
numpy's own error handling for them (a singular matrix raises LinAlgError), without the
per-call argument checks.

The results are numpy's to the bit: for a float64 square matrix, `np.linalg.inv(a)` is
`_umath_linalg.inv(a, signature="d->d")` in this error state, `np.linalg.solve(a, b)` (b a vector)
is `solve1`. The error state is numpy's
`errstate(call=..., invalid="call", over/divide/under="ignore")`, built once.
"""

from __future__ import annotations

import numpy as np


def _singular(err, flag):
    raise np.linalg.LinAlgError("Singular matrix")


try:  # numpy's internals (2.x); without them, numpy's public functions
    from numpy._core._multiarray_umath import _make_extobj
    from numpy._core._ufunc_config import _extobj_contextvar
    from numpy.linalg import _umath_linalg

    _ERRORS = _make_extobj(
        call=_singular, invalid="call", over="ignore", divide="ignore", under="ignore"
    )
except (ImportError, AttributeError, TypeError):  # pragma: no cover
    _umath_linalg = None


def inv(a: np.ndarray) -> np.ndarray:
    """np.linalg.inv of a float64 square matrix."""
    if _umath_linalg is None:  # pragma: no cover
        return np.linalg.inv(a)
    token = _extobj_contextvar.set(_ERRORS)
    try:
        return _umath_linalg.inv(a, signature="d->d")
    finally:
        _extobj_contextvar.reset(token)


def solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.linalg.solve(a, b) for a float64 square matrix a and a float64 vector b."""
    if _umath_linalg is None:  # pragma: no cover
        return np.linalg.solve(a, b)
    token = _extobj_contextvar.set(_ERRORS)
    try:
        return _umath_linalg.solve1(a, b, signature="dd->d")
    finally:
        _extobj_contextvar.reset(token)
