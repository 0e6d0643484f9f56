"""The ASA-MDP perturbation model (paper Eqs. 12-13), and the standard additive alternative.

The adversary outputs a_bar = (a_bar_s, a_bar_a), each clipped to [-1, 1]. The environment receives
a_tilde = clip(a + eta * a_bar_a, -1, 1). Reward and transition use the true state and a_tilde.
What the protagonist sees depends on the observation threat model (before its own normalisation):

- ``multiplicative`` (the paper's, the default and the only one training uses):
  s_tilde = s * (1 + kappa * a_bar_s), a relative perturbation of the raw observation;
- ``additive`` (the L-infinity ball of SA-PPO / ATLA): s_tilde = s + kappa * sigma * a_bar_s, with
  sigma the per-feature standard deviation of the victim's observation distribution. asabench takes
  sigma from the victim protagonist's own running normaliser, ``normalizer.std(prot.stats)``: exactly
  the statistics of the observations it was trained on (as SA-PPO scales eps by the dataset's std).
  A victim trained with normalize_observations off never updates its statistics (count 0), and
  ``normalizer.std`` is then 1 for every feature: the ball is a plain kappa-ball of raw units.

kappa = 0 gives NR-MDP, eta = 0 gives SA-MDP, both zero the plain MDP (under either threat model).
"""

from __future__ import annotations

import jax.numpy as jnp

THREAT_MODELS = ("multiplicative", "additive")


def check_threat(threat: str) -> str:
    """`threat` if it names an observation threat model, else a ValueError naming the valid ones."""
    if threat not in THREAT_MODELS:
        raise ValueError(f"unknown observation threat model {threat!r}; valid: {', '.join(THREAT_MODELS)}")
    return threat


def perturb_observation(obs, a_bar_s, kappa):
    """The multiplicative threat model: s * (1 + kappa * a_bar_s)."""
    return obs * (1.0 + kappa * jnp.clip(a_bar_s, -1.0, 1.0))


def perturb_observation_additive(obs, a_bar_s, kappa, sigma):
    """The additive threat model: s + kappa * sigma * a_bar_s (sigma: per-feature std, [..., d_s] or [d_s])."""
    return obs + kappa * sigma * jnp.clip(a_bar_s, -1.0, 1.0)


def perceived_observation(obs, a_bar_s, kappa, threat: str = "multiplicative", sigma=None):
    """What the protagonist sees under `threat` (sigma: the additive model's per-feature scale)."""
    if check_threat(threat) == "multiplicative":
        return perturb_observation(obs, a_bar_s, kappa)
    if sigma is None:
        raise ValueError("the additive threat model needs sigma, the victim's per-feature observation std")
    return perturb_observation_additive(obs, a_bar_s, kappa, sigma)


def perturb_action(action, a_bar_a, eta):
    return jnp.clip(action + eta * jnp.clip(a_bar_a, -1.0, 1.0), -1.0, 1.0)


def observation_bounds(obs, kappa, threat: str = "multiplicative", sigma=None):
    """The set B_s(s): every observation the adversary can produce, elementwise [lo, hi]."""
    if check_threat(threat) == "additive":
        if sigma is None:
            raise ValueError("the additive threat model needs sigma, the victim's per-feature observation std")
        return obs - kappa * sigma, obs + kappa * sigma
    a = obs * (1.0 - kappa)
    b = obs * (1.0 + kappa)
    return jnp.minimum(a, b), jnp.maximum(a, b)


def action_bounds(action, eta):
    """The set B_a(a) before the final clip to the action box."""
    return jnp.clip(action - eta, -1.0, 1.0), jnp.clip(action + eta, -1.0, 1.0)
