"""Intervals and tests for success rates (fdl.evaluate.proportions): coverage at n = 20, no collapse
at 0 or n, the paired difference, McNemar's exact test and Holm's correction."""

import numpy as np
import pytest

from fdl.evaluate.proportions import clopper_pearson, holm, mcnemar_p, newcombe_paired, wilson

N, REPS = 20, 4000


@pytest.mark.parametrize("p", [0.05, 0.5, 0.95])
def test_the_rate_interval_covers_p_at_n_20(p):
    successes = np.random.default_rng(0).binomial(N, p, size=REPS)
    intervals = {k: clopper_pearson(int(k), N) for k in np.unique(successes)}
    covered = np.mean([intervals[k][0] <= p <= intervals[k][1] for k in successes])
    assert covered >= 0.93, covered


def test_the_rate_interval_is_wide_at_0_and_n():
    low, high = clopper_pearson(0, N)
    assert low == 0.0 and 0.13 < high < 0.2  # 0/20 is not certainty: up to about 17 %
    low, high = clopper_pearson(N, N)
    assert high == 1.0 and 0.8 < low < 0.87
    assert wilson(0, N)[1] > 0.1  # the score interval does not collapse either
    with pytest.raises(ValueError, match="count"):
        clopper_pearson(2.5, N)
    with pytest.raises(ValueError, match="successes <= n"):
        clopper_pearson(21, N)


@pytest.mark.parametrize(
    ("p_a", "p_b", "rho"), [(0.5, 0.5, 0.0), (0.7, 0.4, 0.3), (0.95, 0.9, 0.5), (0.1, 0.05, 0.0)]
)
def test_the_paired_difference_interval_covers_the_difference(p_a, p_b, rho):
    """Paired Bernoulli outcomes of two methods on the same seeds, correlated through a
    shared latent draw."""
    rng = np.random.default_rng(1)
    shared = rng.random((REPS, N)) < rho
    u = rng.random((REPS, N))
    a = np.where(shared, u, rng.random((REPS, N))) < p_a
    b = np.where(shared, u, rng.random((REPS, N))) < p_b
    truth = p_a - p_b
    covered = 0
    for x, y in zip(a, b, strict=True):
        low, high = newcombe_paired(
            int((x & y).sum()), int((x & ~y).sum()), int((~x & y).sum()), int((~x & ~y).sum())
        )
        covered += low <= truth <= high
    assert covered / REPS >= 0.93, covered / REPS


def test_the_paired_difference_does_not_collapse_when_both_methods_always_succeed():
    low, high = newcombe_paired(N, 0, 0, 0)
    assert low < -0.1 and high > 0.1 and low <= 0.0 <= high
    low, high = newcombe_paired(0, N, 0, 0)  # a always, b never
    assert 0.75 < low <= high == 1.0


def test_mcnemar_and_holm():
    assert mcnemar_p(0, 6) == pytest.approx(2 * 0.5**6) and mcnemar_p(0, 0) == 1.0
    assert mcnemar_p(3, 3) == 1.0
    adjusted = holm([0.01, 0.04, 0.03, 0.005])
    # 4 x 0.005, 3 x 0.01, then max(2 x 0.03, ...)
    assert adjusted == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert holm([]) == []
    with pytest.raises(ValueError, match="p-values"):
        holm([1.5])
