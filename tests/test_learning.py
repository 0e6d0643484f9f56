"""PPO actually learns: CartpoleBalance at a tiny configuration, well above the untrained policy."""

import jax
import numpy as np
import pytest

from asabench import config, trainer


@pytest.mark.slow
def test_ppo_learns_cartpole_balance():
    # Three seeds in one vmapped program, judged by their median: one seed's evaluation swings by
    # 100+ between neighbouring iterations mid-training, and which float path XLA takes on a given
    # CPU (AVX-512 or not) decides where in those swings a single seed ends (149 on one machine,
    # 248 on another, at 8e5 steps). By 1.2e6 steps every seed has settled near the maximum.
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
