"""Clean return of PPO on the CPU learning test's configuration under each entropy estimator.

    .venv/bin/python tools/entropy_estimators.py          # about 2.5 minutes per estimator on 2 cores

The README's design notes quote its output (CartpoleBalance, 8e5 steps, seed 0, 16 evaluation
episodes); tests/test_learning.py asserts the default ('gaussian') learns.
"""

import sys
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from asabench import config, provenance, trainer  # noqa: E402

LEARNING_TEST = {"env": "CartpoleBalance", "method": "ppo", "num_envs": 64, "batch_size": 64, "num_minibatches": 4,
                 "unroll_length": 16, "num_updates_per_batch": 4, "action_repeat": 2, "episode_length": 250,
                 "num_timesteps": 800_000, "num_eval_envs": 16}

print(f"code {provenance.code_version()}, {jax.devices()[0].platform}")
for estimator in config.ENTROPY_ESTIMATORS:
    cfg = config.resolve({**LEARNING_TEST, "entropy_estimator": estimator})
    tr = trainer.make_train(cfg)
    state = tr.init_seeds(trainer.seed_keys([0]))
    for i in range(cfg.num_iterations):
        state, metrics = tr.iterate(state, tr.phase(i))
    ret = float(np.mean(jax.device_get(tr.evaluate(state, trainer.seed_keys([123])))))
    print(f"{estimator:9s} clean return {ret:6.1f} (max 250), final protagonist entropy "
          f"{float(metrics['protagonist/entropy'][0]):.3f}")
