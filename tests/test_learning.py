"""PPO actually learns: CartpoleBalance at a tiny configuration, well above the untrained policy."""

import jax
import numpy as np
import pytest

from asabench import config, trainer


@pytest.mark.slow
def test_ppo_learns_cartpole_balance():
    cfg = config.resolve({
        "env": "CartpoleBalance", "method": "ppo", "num_envs": 64, "batch_size": 64, "num_minibatches": 4,
        "unroll_length": 16, "num_updates_per_batch": 4, "action_repeat": 2, "episode_length": 250,
        "num_timesteps": 800_000, "num_eval_envs": 16,
    })
    tr = trainer.make_train(cfg)
    state = tr.init_seeds(trainer.seed_keys([0]))
    keys = trainer.seed_keys([123])
    before = float(np.mean(jax.device_get(tr.evaluate(state, keys))))
    for i in range(cfg.num_iterations):
        state, metrics = tr.iterate(state, tr.phase(i))
    after = float(np.mean(jax.device_get(tr.evaluate(state, keys))))
    # 250 is the maximum (reward <= 1 per env step); an untrained policy gets well under 100.
    assert before < 120, before
    assert after > 190 and after > before + 80, (before, after)
