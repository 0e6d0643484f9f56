"""PPO actually learns: CartpoleBalance at a tiny configuration, well above the untrained policy."""

import numpy as np
import pytest

from asabench import learning_check

SEEDS = 6


@pytest.mark.slow
def test_ppo_learns_cartpole_balance():
    # Six seeds in one vmapped program, evaluated every 10 iterations (asabench.learning_check). At
    # this tiny batch and the paper's learning rate (1e-3) PPO reaches near the maximum within about
    # 4e5 steps and then some seeds collapse and recover by 100+ between neighbouring evaluations; where in those
    # swings a seed's last evaluation lands depends on the float path XLA takes (the CPU's
    # generation, the batch shape, so also how many seeds share the program). Two CI machines
    # reported as "AMD EPYC" ended the same code's seeds at (248, 250, 250, 250, 250, 231) and at
    # (138, 127, 248, 234, 250, 55) after 1.6e6 steps. So the test judges what PPO reached (each
    # seed's best evaluation) and what it kept (the second half's evaluations), not one snapshot.
    # On the second machine this test's evaluations gave bests of (249, 244, 249, 249, 250, 248)
    # and second-half means of (213, 104, 119, 193, 249, 54): 155 against 100 untrained. The
    # collapses happen with every entropy bonus and are deepest with the default Gaussian one
    # (README design notes; tools/entropy_estimators.py).
    run = learning_check.track(range(SEEDS))
    before, evals = run["before"], run["evals"]  # [seeds], [evaluations, seeds]
    best, kept = evals.max(axis=0), evals[len(evals) // 2:].mean(axis=0)
    # 250 is the maximum (reward <= 1 per env step); untrained, seeds 0-5 get 64-129, so a policy
    # that does not learn stays far below 220 in every one of its 16-episode evaluations.
    assert np.median(before) < 120, before
    assert np.median(best) > 220, (before, evals)
    assert kept.mean() > before.mean() + 30, (before, evals)
