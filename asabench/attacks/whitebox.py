"""White-box observation attacks in the multiplicative budget (beyond the paper).

As in the SA-PPO / ATLA line of work, the attacker knows the victim's networks:
- mad: maximise KL(pi(.|s) || pi(.|s_tilde)) (Zhang et al. 2020's MAD attack);
- critic: minimise the victim's value V(s_tilde).
Both search delta in [-1, 1]^d_s, s_tilde = s (1 + kappa delta), by projected sign-gradient steps
from a random start (the KL gradient vanishes at delta = 0). The `-hybrid` variants add uniform
action noise within eta. It plugs into `Game` as an adversary whose `params` are the victim's.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from asabench.networks import Protagonist, _loc_scale
from asabench.normalizer import normalize
from asabench.perturbation import perturb_observation


def gaussian_kl(logits_p, logits_q):
    """KL(p || q) of diagonal Gaussians given as logits (loc, softplus scale)."""
    mp, sp = _loc_scale(logits_p)
    mq, sq = _loc_scale(logits_q)
    return jnp.sum(jnp.log(sq / sp) + (sp**2 + (mp - mq) ** 2) / (2 * sq**2) - 0.5, axis=-1)


@dataclass(frozen=True)
class WhiteBoxAdversary:
    objective: str
    """mad or critic."""
    protagonist: Protagonist
    obs_size: int
    action_size: int
    random_action: bool = False
    steps: int = 10
    step_size: float = 0.25
    """Sign-gradient step, as a fraction of the box's half-width."""
    learned: bool = False

    def _objective(self, victim, obs, kappa):
        """The quantity to maximise, as a function of delta, summed over the batch."""
        x0 = normalize(victim["stats"], obs)
        logits0 = jax.lax.stop_gradient(self.protagonist._policy.apply(victim["params"]["policy"], x0))

        def f(delta):
            x = normalize(victim["stats"], perturb_observation(obs, delta, kappa))
            if self.objective == "mad":
                logits = self.protagonist._policy.apply(victim["params"]["policy"], x)
                return jnp.sum(gaussian_kl(logits0, logits))
            return -jnp.sum(self.protagonist.value(victim["params"], x))

        return f

    def attack(self, victim, obs, key, kappa):
        f = jax.grad(self._objective(victim, obs, kappa))
        delta = jax.random.uniform(key, obs.shape, obs.dtype, -0.5, 0.5)

        def step(delta, _):
            return jnp.clip(delta + self.step_size * jnp.sign(f(delta)), -1.0, 1.0), None

        delta, _ = jax.lax.scan(step, delta, None, length=self.steps)
        return jax.lax.stop_gradient(delta)

    def sample(self, params, obs, key):
        k_s, k_a = jax.random.split(key)
        a_s = self.attack(params["victim"], obs, k_s, params["kappa"])
        batch = obs.shape[:-1]
        if self.random_action:
            a_a = jax.random.uniform(k_a, batch + (self.action_size,), obs.dtype, -1.0, 1.0)
        else:
            a_a = jnp.zeros(batch + (self.action_size,), obs.dtype)
        return a_s, a_a, None, jnp.zeros(batch, obs.dtype)

    def mode(self, params, obs, key=None):
        return self.sample(params, obs, key)[:2]
