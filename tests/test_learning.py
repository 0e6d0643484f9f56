"""PPO actually learns: CartpoleBalance at a tiny configuration, well above the untrained policy."""

import jax
import numpy as np
import pytest

from asabench import config, trainer

SEEDS = 6


@pytest.mark.slow
def test_ppo_learns_cartpole_balance():
    # Six seeds in one vmapped program, judged by their median: a seed's evaluation swings by
    # 100+ between neighbouring iterations mid-training, and the float path XLA takes (the CPU, the
    # batch shape, so also how many seeds share the program) decides where in those swings a seed
    # ends. Seed 0 alone at 8e5 steps ended above 190 on earlier CI machines and at 149 on an AMD
    # EPYC one. Seeds 0-2 vmapped as three at 1.2e6 steps all ended near the maximum (247-249)
    # on that EPYC and at (158, 141, 250) on a later one (CI of 2b60825), where seeds 0-5 vmapped
    # as six gave (168, 249, 249, 250, 250, 55) at 1.2e6 and (248, 250, 250, 250, 250, 231) at 1.6e6.
    cfg = config.resolve({
        "env": "CartpoleBalance", "method": "ppo", "num_envs": 64, "batch_size": 64, "num_minibatches": 4,
        "unroll_length": 16, "num_updates_per_batch": 4, "action_repeat": 2, "episode_length": 250,
        "num_timesteps": 1_600_000, "num_eval_envs": 16,
    })
    tr = trainer.make_train(cfg)
    state = tr.init_seeds(trainer.seed_keys(range(SEEDS)))
    keys = trainer.seed_keys(range(123, 123 + SEEDS))

    def per_seed(state):
        return np.asarray(jax.device_get(tr.evaluate(state, keys))).reshape(SEEDS, -1).mean(axis=1)

    before = per_seed(state)
    for i in range(cfg.num_iterations):
        state, metrics = tr.iterate(state, tr.phase(i))
    after = per_seed(state)
    # 250 is the maximum (reward <= 1 per env step); untrained, seeds 0-5 get 64-129.
    assert np.median(before) < 120, before
    assert np.median(after) > 200 and (after - before).mean() > 80, (before, after)
