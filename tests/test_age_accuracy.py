"""The student's accuracy by cache age (fdl.analysis.age_accuracy): pairs land in their age's bin,
a perfect prediction explains all of a bin's variance, the bin's mean none of it, and queries older
than the trained ages are counted."""

import numpy as np
import pytest

from fdl.analysis.age_accuracy import AGE_EDGES_S, AgeBins


def _pairs(rng, n, k=4, d=9):
    return rng.normal(size=(n, k, d)), np.ones((n, k), bool)


def test_a_perfect_prediction_explains_everything_and_the_bin_mean_nothing():
    rng = np.random.default_rng(0)
    true, mask = _pairs(rng, 40)
    ages = np.full(40, 0.07)  # one bin: [0.05, 0.1)
    mean = np.broadcast_to(true.mean(axis=(0, 1, 2)), true.shape)
    bins = AgeBins(trained_max_s=None)
    bins.add(ages, {"force": true.copy(), "delay": mean}, {"force": true, "delay": true}, mask)
    (row,) = bins.report()
    assert (row["age_from_s"], row["age_to_s"], row["queries"]) == (0.05, 0.1, 40)
    assert row["fve_force"] == pytest.approx(1.0) and row["rmse_force"] == pytest.approx(0.0)
    assert row["fve_delay"] == pytest.approx(0.0, abs=1e-12)
    assert row["rmse_delay"] == pytest.approx(true.std())


def test_pairs_are_binned_by_age_masked_steps_left_out_and_old_queries_counted():
    rng = np.random.default_rng(1)
    true, mask = _pairs(rng, 6)
    learned = true + 0.1
    ages = np.array([0.01, 0.02, 0.12, 0.25, 0.5, 0.9])
    mask[:, 2:] = False
    learned[:, 2:] += 100.0  # masked steps: their error must not count
    bins = AgeBins(trained_max_s=0.3)
    bins.add(ages, {"force": learned, "delay": learned}, {"force": true, "delay": true}, mask)
    rows = bins.report()
    assert [(r["age_from_s"], r["queries"]) for r in rows] == [
        (0.0, 2),
        (0.1, 1),
        (0.2, 1),
        (0.4, 2),
    ]
    assert [r["older_than_trained"] for r in rows] == [0.0, 0.0, 0.0, 1.0]
    assert all(r["rmse_force"] == pytest.approx(0.1) for r in rows)
    assert rows[-1]["age_to_s"] == AGE_EDGES_S[-1]
