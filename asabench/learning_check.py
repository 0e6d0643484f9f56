"""PPO on CartpoleBalance at a configuration a 2-core CPU trains in minutes: the learning test's.

tests/test_learning.py asserts on it and tools/entropy_estimators.py compares entropy bonuses on
it; both train through :func:`track`, so they measure the same thing.
"""

from __future__ import annotations

from typing import Iterable

CONFIG = {"env": "CartpoleBalance", "method": "ppo", "num_envs": 64, "batch_size": 64, "num_minibatches": 4,
          "unroll_length": 16, "num_updates_per_batch": 4, "action_repeat": 2, "episode_length": 250,
          "num_timesteps": 1_200_000, "num_eval_envs": 16}
EVAL_EVERY = 10  # iterations between clean evaluations
EVAL_SEED = 123  # evaluation keys are EVAL_SEED + i for the i-th trained seed


def track(seeds: Iterable[int], overrides: dict | None = None, eval_every: int = EVAL_EVERY) -> dict:
    """Train `seeds` in one vmapped program and evaluate each every `eval_every` iterations.

    Returns numpy arrays: before [seeds] (untrained), evals [evaluations, seeds] (the mean of each
    seed's num_eval_envs deterministic episodes), entropy [seeds] (the protagonist's at the last
    iteration, as the config's estimator measures it).
    """
    import jax
    import numpy as np

    from asabench import config, trainer

    seeds = list(seeds)
    cfg = config.resolve({**CONFIG, **(overrides or {})})
    tr = trainer.make_train(cfg)
    state = tr.init_seeds(trainer.seed_keys(seeds))
    keys = trainer.seed_keys(range(EVAL_SEED, EVAL_SEED + len(seeds)))

    def per_seed(state):
        return np.asarray(jax.device_get(tr.evaluate(state, keys))).reshape(len(seeds), -1).mean(axis=1)

    before, evals = per_seed(state), []
    for i in range(cfg.num_iterations):
        state, metrics = tr.iterate(state, tr.phase(i))
        if (i + 1) % eval_every == 0:
            evals.append(per_seed(state))
    entropy = np.asarray(jax.device_get(metrics["protagonist/entropy"])).reshape(len(seeds), -1).mean(axis=1)
    return {"before": before, "evals": np.stack(evals), "entropy": entropy}
