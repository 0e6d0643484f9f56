"""White-box observation attacks by projected gradient search (beyond the paper).

As in the SA-PPO / ATLA line of work, the attacker knows the victim's networks:
- mad: maximise KL(pi(.|s) || pi(.|s_tilde)) (Zhang et al. 2020's MAD attack);
- critic: minimise the victim's value V(s_tilde).
Both search delta in [-1, 1]^d_s, s_tilde the game's threat model applied to delta (s (1 + kappa
delta), the default, or s + kappa sigma delta with sigma the victim's normaliser std: see
`asabench.perturbation`), by projected sign-gradient (L-infinity PGD) steps. The `-hybrid` variants
add uniform action noise within eta. It plugs into `Game` as an adversary whose `params` are the
victim's (`evaluation.whitebox_state`).

The search's defaults are the original attack (10 steps of 0.25 from one start uniform in
[-0.5, 0.5]; the KL gradient vanishes at delta = 0), which stored results were made with: they are
reproduced bit for bit. `portfolio_variant` is a much stronger search (more steps, a decaying step,
parallel restarts, the best iterate of each state kept).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from asabench import networks
from asabench.networks import Protagonist, _loc_scale
from asabench.normalizer import normalize, std
from asabench.perturbation import check_threat, perceived_observation

INITS = ("uniform", "mixed")


def gaussian_kl(logits_p, logits_q):
    """KL(p || q) of diagonal Gaussians given as logits (loc, softplus scale)."""
    return networks.gaussian_kl(*_loc_scale(logits_p), *_loc_scale(logits_q))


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
    """Sign-gradient step (the first one where `final_step_size` is set), as a fraction of the box's half-width."""
    learned: bool = False
    final_step_size: float | None = None
    """None: every step is `step_size`. Else the step decays geometrically from `step_size` at the
    first step to `final_step_size` at the last."""
    restarts: int = 1
    """Independent searches from different starts, run in parallel (vmap); each state keeps the
    delta of the restart with the highest objective at that state."""
    init: str = "uniform"
    """Starts: 'uniform': each uniform in [-0.5, 0.5]^d_s (restart 0 from the attack's key, as the
    original). 'mixed': restart 0 as 'uniform', restart 1 a random corner of the box, the others
    uniform over the whole box [-1, 1]^d_s."""
    keep_best: bool = False
    """Keep each state's best iterate over the whole search (start and every step), not the last."""
    threat: str = "multiplicative"
    """The observation threat model searched; it must be that of the `Game` the attacker plays in."""

    def __post_init__(self):
        if self.objective not in ("mad", "critic"):
            raise ValueError(f"unknown white-box objective {self.objective!r}; valid: mad, critic")
        check_threat(self.threat)
        if self.init not in INITS:
            raise ValueError(f"unknown white-box init {self.init!r}; valid: {', '.join(INITS)}")
        if self.steps < 0 or self.restarts < 1:
            raise ValueError(f"a white-box search needs steps >= 0 and restarts >= 1 "
                             f"(got {self.steps}, {self.restarts})")

    @property
    def _original(self) -> bool:
        """Whether this is the original search (one start, constant step, the last iterate), run by its own code."""
        return self.restarts == 1 and self.final_step_size is None and not self.keep_best and self.init == "uniform"

    def step_sizes(self) -> np.ndarray:
        """[steps] the step size of each step (float32)."""
        if self.final_step_size is None:
            return np.full(self.steps, self.step_size, np.float32)
        return np.geomspace(self.step_size, self.final_step_size, self.steps).astype(np.float32)

    def _per_state(self, victim, obs, kappa):
        """delta -> [batch] the quantity each state's search maximises."""
        x0 = normalize(victim["stats"], obs)
        logits0 = jax.lax.stop_gradient(self.protagonist._policy.apply(victim["params"]["policy"], x0))
        sigma = None if self.threat == "multiplicative" else std(victim["stats"])

        def f(delta):
            x = normalize(victim["stats"], perceived_observation(obs, delta, kappa, self.threat, sigma))
            if self.objective == "mad":
                logits = self.protagonist._policy.apply(victim["params"]["policy"], x)
                return gaussian_kl(logits0, logits)
            return -self.protagonist.value(victim["params"], x)

        return f

    def _objective(self, victim, obs, kappa):
        """The quantity to maximise, as a function of delta, summed over the batch (states are independent)."""
        f = self._per_state(victim, obs, kappa)
        return lambda delta: jnp.sum(f(delta))

    def starts(self, obs, key):
        """[restarts, *obs.shape] the searches' starting deltas."""
        first = jax.random.uniform(key, obs.shape, obs.dtype, -0.5, 0.5)  # the original attack's start
        if self.restarts == 1:
            return first[None]
        keys = jax.random.split(jax.random.fold_in(key, 1), self.restarts - 1)
        if self.init == "uniform":
            rest = jax.vmap(lambda k: jax.random.uniform(k, obs.shape, obs.dtype, -0.5, 0.5))(keys)
        else:
            rest = jax.vmap(lambda k: jax.random.uniform(k, obs.shape, obs.dtype, -1.0, 1.0))(keys)
            corner = jnp.where(jax.random.bernoulli(keys[0], 0.5, obs.shape), 1.0, -1.0).astype(obs.dtype)
            rest = rest.at[0].set(corner)
        return jnp.concatenate([first[None], rest], 0)

    def search(self, victim, obs, key, kappa, trace: bool = False):
        """-> (delta [*obs.shape], its objective [batch], and with `trace` every restart's iterates
        [restarts, steps, *obs.shape], else None).

        Each restart runs projected sign-gradient ascent; each state then keeps the restart (and,
        with keep_best, the iterate) of the highest objective at that state."""
        f = self._per_state(victim, obs, kappa)

        def total(delta):  # the batch's sum (states are independent: its gradient is each state's), and each state's
            v = f(delta)
            return jnp.sum(v), v

        value_and_grad = jax.value_and_grad(total, has_aux=True)
        sizes = jnp.asarray(self.step_sizes())

        def one(start):
            def step(carry, size):
                delta, best, best_v = carry
                (_, v), g = value_and_grad(delta)
                if self.keep_best:
                    better = v > best_v
                    best, best_v = jnp.where(better[..., None], delta, best), jnp.where(better, v, best_v)
                delta = jnp.clip(delta + size * jnp.sign(g), -1.0, 1.0)
                return (delta, best, best_v), (delta if trace else None)

            init = (start, start, jnp.full(start.shape[:-1], -jnp.inf, start.dtype))
            (delta, best, best_v), path = jax.lax.scan(step, init, sizes)
            v = f(delta)
            if self.keep_best:
                better = v > best_v
                delta, v = jnp.where(better[..., None], delta, best), jnp.where(better, v, best_v)
            return delta, v, path

        deltas, values, paths = jax.vmap(one)(self.starts(obs, key))  # [R, *batch, d], [R, *batch]
        pick = jnp.argmax(values, axis=0)  # per state, not per batch
        delta = jnp.take_along_axis(deltas, pick[None, ..., None], axis=0)[0]
        value = jnp.take_along_axis(values, pick[None], axis=0)[0]
        return delta, value, paths

    def attack(self, victim, obs, key, kappa):
        """-> delta [*obs.shape] in [-1, 1], the perturbation the protagonist is shown."""
        if self._original:
            return self._original_attack(victim, obs, key, kappa)
        return jax.lax.stop_gradient(self.search(victim, obs, key, kappa)[0])

    def _original_attack(self, victim, obs, key, kappa):
        """The original search, as it made the stored results."""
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


# The portfolio's strong search: 50 steps decaying geometrically from 0.5 (a full move across half
# the box) to 0.05, 8 parallel restarts (the original start, a random corner, six uniform over the
# box), each state keeping its best iterate. 400 victim gradients per state and step, against the
# original's 10.
PORTFOLIO_PGD = {"steps": 50, "step_size": 0.5, "final_step_size": 0.05, "restarts": 8, "init": "mixed",
                 "keep_best": True}


def portfolio_variant(objective: str, protagonist: Protagonist, obs_size: int, action_size: int,
                      random_action: bool = False, threat: str = "multiplicative") -> WhiteBoxAdversary:
    """The portfolio's strong white-box attacker (`PORTFOLIO_PGD`) for `objective` (mad or critic)."""
    return WhiteBoxAdversary(objective, protagonist, obs_size, action_size, random_action=random_action,
                             threat=threat, **PORTFOLIO_PGD)
