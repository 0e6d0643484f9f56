"""One joint rollout of protagonist and adversary (a `lax.scan` over agent steps).

Each step: the adversary observes the true state s and samples a_bar; the protagonist sees
s_tilde = s (1 + kappa a_bar_s) (or, under the additive threat model, s + kappa sigma a_bar_s: see
`asabench.perturbation`) and samples a; the environment receives
clip(a + eta a_bar_a). The same transitions train both players (the adversary's reward is -r),
so no second rollout is needed.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from asabench.envs import EnvState, TaskEnv, select
from asabench.networks import Adversary, Protagonist
from asabench.normalizer import normalize, std
from asabench.perturbation import check_threat, observation_bounds, perceived_observation, perturb_action


@dataclass(frozen=True)
class Game:
    """The two players and the budgets: everything a rollout or an evaluation needs."""

    env: TaskEnv
    protagonist: Protagonist
    adversary: Adversary
    eta: float
    kappa: float
    normalize_observations: bool = True
    protagonist_mean: bool = False
    """A frozen victim that acts with its mean action (config victim_action='mean')."""
    threat: str = "multiplicative"
    """The observation threat model (`perturbation.THREAT_MODELS`). Training always uses the paper's
    multiplicative one; the additive one scales the ball by the victim protagonist's normaliser std."""

    def __post_init__(self):
        check_threat(self.threat)
        # A white-box attacker searches its own copy of the ball: it must be this game's.
        searched = getattr(self.adversary, "threat", self.threat)
        if searched != self.threat:
            raise ValueError(f"the adversary searches the {searched} threat model but the game is {self.threat}; "
                             f"build it with threat={self.threat!r}")

    def observation_scale(self, prot):
        """The additive threat model's per-feature sigma: the victim's running normaliser std (1 where
        its statistics are empty, as with normalize_observations off). None for the multiplicative."""
        return None if self.threat == "multiplicative" else std(prot.stats)

    def perceive(self, prot, obs, a_s):
        """What the protagonist `prot` sees of the true observations `obs` under a_bar_s: every place
        that perturbs an observation goes through here."""
        return perceived_observation(obs, a_s, self.kappa, self.threat, self.observation_scale(prot))

    def observation_bounds(self, prot, obs):
        """-> (lo, hi): the elementwise box of everything `perceive` can return for `obs`."""
        return observation_bounds(obs, self.kappa, self.threat, self.observation_scale(prot))

    def perturbation(self, adv, obs, key, deterministic=False):
        """-> (a_bar_s, a_bar_a, raw, log_prob) for a batch of true observations."""
        obs_a = normalize(adv.stats, obs, self.normalize_observations)
        if deterministic:
            a_s, a_a = self.adversary.mode(adv.params, obs_a, key)
            return a_s, a_a, None, None
        return self.adversary.sample(adv.params, obs_a, key)

    def protagonist_input(self, prot, obs_p):
        return normalize(prot.stats, obs_p, self.normalize_observations)

    def act(self, prot, adv, obs, key):
        """One joint action (the protagonist's sampled unless protagonist_mean). -> (transition fields,
        perturbed action for the env)."""
        k_a, k_p = jax.random.split(key)
        a_s, a_a, raw_a, logp_a = self.perturbation(adv, obs, k_a)
        obs_p = self.perceive(prot, obs, a_s)
        if self.protagonist_mean:
            # Only a frozen victim acts so, and it never learns: its raw action and log-prob are unused.
            action = self.protagonist.mode(prot.params, self.protagonist_input(prot, obs_p))
            raw_p, logp_p = jnp.zeros_like(action), jnp.zeros(action.shape[:-1], action.dtype)
        else:
            action, raw_p, logp_p = self.protagonist.sample(prot.params, self.protagonist_input(prot, obs_p), k_p)
        # How much of each budget the adversary spends (paper: a naive hybrid spends it unevenly).
        used = lambda a: jnp.mean(jnp.abs(jnp.clip(a, -1.0, 1.0)), axis=-1)  # noqa: E731
        fields = {"obs_p": obs_p, "raw_p": raw_p, "log_prob_p": logp_p,
                  "raw_a": raw_a, "log_prob_a": logp_a,
                  "obs_budget_used": used(a_s), "action_budget_used": used(a_a)}
        return fields, perturb_action(action, a_a, self.eta)


def unroll(game: Game, prot, adv, env_state: EnvState, first_state: EnvState, key, length: int):
    """`length` agent steps of every environment, auto-resetting finished ones to `first_state`.

    Returns the new env state, time-major transitions [T, E, ...], and the protagonist's
    perturbed view of the state reached at the end (for the bootstrap value).
    """
    v_step = jax.vmap(game.env.step)

    def step(state, k):
        obs = state.obs
        fields, env_action = game.act(prot, adv, obs, k)
        nxt, reward, term, trunc = v_step(state, env_action)
        done = jnp.maximum(term, trunc)
        diverged = ~jnp.all(jnp.isfinite(nxt.obs), axis=-1)
        # A diverged state's observation is NaN; it is only ever a terminal one (TaskEnv ends the
        # episode), whose value GAE multiplies by zero, and NaN * 0 would still be NaN.
        final_obs = jnp.where(diverged[:, None], 0.0, nxt.obs)
        fields.update(obs_a=obs, reward=reward, termination=term, done=done,
                      final_obs=final_obs, ep_return=nxt.ep_return * done,
                      diverged=diverged.astype(jnp.float32))
        return select(done, first_state, nxt), fields

    keys = jax.random.split(key, length + 1)
    env_state, traj = jax.lax.scan(step, env_state, keys[:-1])
    return env_state, traj, seen_final(game, adv, env_state.obs, keys[-1], prot)


def seen_final(game: Game, adv, final_obs, key, prot=None):
    """The protagonist's view of true states it has not acted on ([..., obs]: where an unroll or an
    episode ended), drawn from the adversary as at every step it acted on; the identity where kappa = 0.
    `prot` (the protagonist's PlayerState) is needed only by the additive threat model's sigma."""
    if prot is None and game.threat != "multiplicative":
        raise ValueError(f"seen_final under the {game.threat} threat model needs the protagonist (prot=)")
    a_s, _, _, _ = game.perturbation(adv, final_obs, key)
    return game.perceive(prot, final_obs, a_s)
