"""Choosing a checkpoint by rollouts (fdl.analysis.rollout_curve): the choice, its ties, and the
cross-fitted gain, which carries no winner's bias."""

import numpy as np

from fdl.analysis.rollout_curve import chosen_step, selection_gain


def test_the_chosen_step_has_the_most_successes_on_the_trials_given_ties_to_the_latest():
    outcomes = {
        500: [True, True, False, False],
        1000: [False, True, True, False],
        1500: [False] * 4,
    }
    assert chosen_step(outcomes, [0, 1]) == 500
    assert chosen_step(outcomes, [1, 2]) == 1000
    assert chosen_step(outcomes, [1]) == 1000  # 500 and 1000 tie: the later
    assert chosen_step(outcomes, [3]) == 1500  # all tie at zero


def test_a_step_better_on_every_trial_is_chosen_on_both_halves_and_gains_its_margin():
    n = 20
    outcomes = {1000: [True] * n, 2000: [i % 4 == 0 for i in range(n)], 3000: [False] * n}
    report = selection_gain(outcomes, last_step=3000)
    assert [f["chosen_step"] for f in report["folds"]] == [1000, 1000]
    assert report["selection_gain"] == 1.0


def test_choosing_among_checkpoints_that_differ_only_by_noise_gains_nothing_on_average():
    # ten checkpoints of one policy: each trial's outcome is the same coin for every one of them
    # except for independent noise; the in-sample best of ten looks better than last, the
    # cross-fitted estimate does not
    rng = np.random.default_rng(0)
    gains, in_sample = [], []
    for _ in range(400):
        outcomes = {step: list(rng.random(20) < 0.5) for step in range(1, 11)}
        gains.append(selection_gain(outcomes, last_step=10)["selection_gain"])
        best = max(sum(o) for o in outcomes.values())
        in_sample.append((best - sum(outcomes[10])) / 20)
    assert abs(np.mean(gains)) < 0.02
    assert np.mean(in_sample) > 0.1
