"""PPO actually learns: CartpoleBalance at a tiny configuration, well above the untrained policy."""

import jax
import numpy as np
import pytest

from asabench import config, trainer


@pytest.mark.slow
def test_ppo_learns_cartpole_balance():
    # Three seeds in one vmapped program, judged by their median: a seed's evaluation swings by
    # 100+ between neighbouring iterations mid-training, and the float path XLA takes (the CPU, the
    # batch shape) decides where in those swings a single seed ends. Seed 0 alone at 8e5 steps
    # ended above 190 on earlier CI machines and at 149 on an AMD EPYC one; vmapped beside seeds
    # 1 and 2 on that same EPYC it ended at 248. By 1.2e6 steps every seed there had settled near
    # the maximum (247-249).
    cfg = config.resolve({
        "env": "CartpoleBalance", "method": "ppo", "num_envs": 64, "batch_size": 64, "num_minibatches": 4,
        "unroll_length": 16, "num_updates_per_batch": 4, "action_repeat": 2, "episode_length": 250,
        "num_timesteps": 1_200_000, "num_eval_envs": 16,
    })
    tr = trainer.make_train(cfg)
    state = tr.init_seeds(trainer.seed_keys([0, 1, 2]))
    keys = trainer.seed_keys([123, 124, 125])

    def per_seed(state):
        return np.asarray(jax.device_get(tr.evaluate(state, keys))).reshape(3, -1).mean(axis=1)

    before = per_seed(state)
    for i in range(cfg.num_iterations):
        state, metrics = tr.iterate(state, tr.phase(i))
    after = per_seed(state)
    # 250 is the maximum (reward <= 1 per env step); an untrained policy gets well under 120.
    assert (before < 120).all(), before
    assert np.median(after) > 200 and (after - before).mean() > 80, (before, after)
