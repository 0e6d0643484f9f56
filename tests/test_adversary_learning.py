"""The adversary actually learns: trained against a frozen victim, it costs that victim more return
than uniform noise of the same budget does, and more than it did before training.

The other tests check the adversary's math (the perturbation, its log-probability, the sign of its
reward) piece by piece; this one checks that together they make PPO minimise the victim's return,
which a flipped sign, a stale normaliser or an adversary update that never reaches the rollout
would each break without failing any of them. With the reward sign flipped in the trainer the
attacker learned to help instead (attacked return 142/107 against noise's 68/91) and this failed.
"""

import jax
import numpy as np
import pytest

from asabench import config, evaluation, trainer
from asabench.networks import Adversary
from asabench.rollout import Game

ETA = 1.0
SEEDS = [0, 1]


@pytest.mark.slow
def test_learned_action_attacker_beats_random_noise_of_the_same_budget():
    # CartpoleBalance is cheap and sensitive to the cart's force. The victim is an untrained
    # protagonist (a frozen network like any other: the attacker never reads its weights), which
    # the action adversary can push at up to ETA of the action range. On the CPU, 2 seeds at 2e5
    # steps took the attacked return from 62/90 (untrained adversary) to 49/61, while uniform
    # noise of the same budget left it at 67/93 and the clean return was 64/94.
    cfg = config.resolve({
        "env": "CartpoleBalance", "method": "nr", "eta": ETA, "kappa": 0.0,
        "num_envs": 64, "batch_size": 64, "num_minibatches": 4, "unroll_length": 16,
        "num_updates_per_batch": 4, "action_repeat": 2, "episode_length": 250,
        "num_timesteps": 200_000, "num_eval_envs": 16,
    })
    # Set as `asabench attack` sets it (config.resolve refuses it by hand): only the adversary learns.
    cfg = config.from_dict({**cfg.to_dict(), "frozen_protagonist": "victims:untrained"})
    tr = trainer.make_train(cfg)
    assert not tr.protagonist_learns and tr.adversary_learns
    env = tr.env
    learned = Game(env, tr.protagonist, tr.adversary, ETA, 0.0, cfg.normalize_observations)
    noise = Game(env, tr.protagonist, Adversary("random", env.obs_size, env.action_size, target="action"),
                 ETA, 0.0, cfg.normalize_observations)

    @jax.jit
    def returns_on_device(state, key):
        def one(st, k):
            k_l, k_n = jax.random.split(k)
            return (evaluation.episode_returns(learned, st.protagonist, st.adversary, k_l, 32).mean(),
                    evaluation.episode_returns(noise, st.protagonist, st.adversary, k_n, 32).mean())
        return jax.vmap(one)(state, jax.random.split(key, len(SEEDS)))

    def attacked_returns(state, key):
        return jax.device_get(returns_on_device(state, key))

    state = tr.init_seeds(trainer.seed_keys(SEEDS))
    victim_before = jax.device_get(state.protagonist)
    key = jax.random.PRNGKey(7)
    before, noise_before = attacked_returns(state, key)
    for i in range(cfg.num_iterations):
        state, _ = tr.iterate(state, tr.phase(i))
    after, noise_after = attacked_returns(state, key)

    # The victim is frozen, so the noise column is a control: the same keys give the same returns.
    np.testing.assert_array_equal(noise_before, noise_after)
    leaves = jax.tree_util.tree_leaves
    for x, y in zip(leaves(victim_before), leaves(jax.device_get(state.protagonist))):
        np.testing.assert_array_equal(x, y)
    msg = f"learned before {before}, after {after}; uniform noise {noise_after}"
    assert (after < noise_after - 10).all(), msg
    assert (after < before - 10).all(), msg
