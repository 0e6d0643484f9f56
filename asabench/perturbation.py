"""The ASA-MDP perturbation model (paper Eqs. 12-13).

The adversary outputs a_bar = (a_bar_s, a_bar_a), each clipped to [-1, 1]. The protagonist sees
s_tilde = s * (1 + kappa * a_bar_s), a multiplicative perturbation of the raw observation (before
the protagonist's own normalisation), and the environment receives
a_tilde = clip(a + eta * a_bar_a, -1, 1). Reward and transition use the true state and a_tilde.
kappa = 0 gives NR-MDP, eta = 0 gives SA-MDP, both zero the plain MDP.
"""

from __future__ import annotations

import jax.numpy as jnp


def perturb_observation(obs, a_bar_s, kappa):
    return obs * (1.0 + kappa * jnp.clip(a_bar_s, -1.0, 1.0))


def perturb_action(action, a_bar_a, eta):
    return jnp.clip(action + eta * jnp.clip(a_bar_a, -1.0, 1.0), -1.0, 1.0)


def observation_bounds(obs, kappa):
    """The set B_s(s): every observation the adversary can produce, elementwise [lo, hi]."""
    a = obs * (1.0 - kappa)
    b = obs * (1.0 + kappa)
    return jnp.minimum(a, b), jnp.maximum(a, b)


def action_bounds(action, eta):
    """The set B_a(a) before the final clip to the action box."""
    return jnp.clip(action - eta, -1.0, 1.0), jnp.clip(action + eta, -1.0, 1.0)
