"""Batched evaluation: every episode of an evaluation runs in parallel in one compiled program.

Episodes start from fresh resets and run the full length with no auto-reset; the return is the
sum of true rewards until the episode ends. The protagonist acts with its mean action unless
`deterministic=False`; an attacker always samples from its policy (a random attacker must).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from asabench.perturbation import perturb_action, perturb_observation
from asabench.rollout import Game


def episode_returns(game: Game, prot, adv, key, num_episodes: int, deterministic: bool = True):
    """-> [num_episodes] returns. Traceable: callers jit and vmap it."""
    keys = jax.random.split(key, num_episodes + 1)
    state = jax.vmap(game.env.reset)(keys[1:])
    v_step = jax.vmap(game.env.step)

    def step(carry, k):
        state, total, alive = carry
        k_a, k_p = jax.random.split(k)
        a_s, a_a, _, _ = game.perturbation(adv, state.obs, k_a)
        obs_p = perturb_observation(state.obs, a_s, game.kappa)
        x = game.protagonist_input(prot, obs_p)
        if deterministic:
            action = game.protagonist.mode(prot.params, x)
        else:
            action = game.protagonist.sample(prot.params, x, k_p)[0]
        nxt, reward, term, trunc = v_step(state, perturb_action(action, a_a, game.eta))
        total = total + reward * alive
        alive = alive * (1.0 - jnp.maximum(term, trunc))
        return (nxt, total, alive), None

    init = (state, jnp.zeros(num_episodes), jnp.ones(num_episodes))
    (_, total, _), _ = jax.lax.scan(step, init, jax.random.split(keys[0], game.env.episode_steps))
    return total
