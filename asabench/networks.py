"""Protagonist and adversary networks, and the tanh-Gaussian distribution they share.

Every policy outputs the mean and (softplus) scale of a Gaussian over a raw vector u; the action
is tanh(u), so it lies in [-1, 1] as the paper requires. Log-probabilities are those of u: the
tanh Jacobian is the same under old and new parameters, so it cancels in PPO's ratio. The entropy
is the unsquashed Gaussian's, unless the loss hands in standard-normal ``noise``: then it is
brax's estimate for the squashed policy (NormalTanhDistribution.entropy), the Gaussian's entropy
plus log|d tanh/du| at one reparameterised sample (config ``entropy_estimator``). The Gaussian's
grows without bound with the scale, so its bonus pulls toward saturated +-1 outputs.

Adversary architectures (`kind`):
- none:     no perturbation (PPO).
- random:   uniform noise in [-1, 1] for the targeted parts, nothing learned (NA-PPO, random attack).
- action:   one head of size d_a (NR-PPO).
- obs:      one head of size d_s (ATLA-PPO).
- naive:    one head of size d_s + d_a, split into (a_bar_s, a_bar_a) (N-HYBRID-PPO).
- two_head: shared trunk; a state head; an action head whose input is the trunk features and the
            sampled a_bar_s. log pi = (log pi_s + log pi_a) / 2 and H = (H_s + H_a) / 2 (paper
            Eqs. 20-21) (ASA-PPO). With head_reduction 'sum' (config adversary_head_reduction) they
            are summed instead: the joint policy's exact log-probability, whose PPO ratio the clip
            bounds as tightly as any other adversary's (the mean halves the log-ratio, so a clip of
            0.3 lets the joint ratio move within [0.49, 1.69]).

`distribution` gives every policy's Gaussian (loc, scale) over its whole raw vector, from which the
trainer measures the exact KL between the policies before and after an update and the adversary's
log-std (the two-head action head's is conditioned on the rollout's a_bar_s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

MIN_STD = 1e-3
ADVERSARY_KINDS = ("none", "random", "action", "obs", "naive", "two_head")
HEAD_REDUCTIONS = ("mean", "sum")


class MLP(nn.Module):
    layer_sizes: Sequence[int]
    activate_final: bool = False

    @nn.compact
    def __call__(self, x):
        for i, size in enumerate(self.layer_sizes):
            x = nn.Dense(size, kernel_init=nn.initializers.lecun_uniform())(x)
            if i < len(self.layer_sizes) - 1 or self.activate_final:
                x = nn.tanh(x)
        return x


# -- tanh-Gaussian over a raw vector -----------------------------------------------------------

def _loc_scale(logits):
    loc, s = jnp.split(logits, 2, axis=-1)
    return loc, jax.nn.softplus(s) + MIN_STD


def gaussian_sample(logits, key):
    loc, scale = _loc_scale(logits)
    return loc + scale * jax.random.normal(key, loc.shape, loc.dtype)


def gaussian_log_prob(logits, raw):
    loc, scale = _loc_scale(logits)
    z = (raw - loc) / scale
    return jnp.sum(-0.5 * z**2 - jnp.log(scale) - 0.5 * math.log(2 * math.pi), axis=-1)


def gaussian_entropy(logits):
    _, scale = _loc_scale(logits)
    return jnp.sum(0.5 + 0.5 * math.log(2 * math.pi) + jnp.log(scale), axis=-1)


def tanh_gaussian_entropy(logits, noise):
    """Entropy of tanh(u), u ~ N(loc, scale), as brax estimates it: the Gaussian's entropy plus
    log|d tanh/du| at u = loc + scale * noise (noise ~ N(0, 1); the gradient reaches loc and scale)."""
    loc, scale = _loc_scale(logits)
    u = loc + scale * noise
    log_det = 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))  # log(1 - tanh(u)^2), stable
    return gaussian_entropy(logits) + jnp.sum(log_det, axis=-1)


def policy_entropy(logits, noise=None):
    """The unsquashed Gaussian's entropy, or with ``noise`` the squashed policy's (brax's estimate)."""
    return gaussian_entropy(logits) if noise is None else tanh_gaussian_entropy(logits, noise)


def gaussian_mode(logits):
    return _loc_scale(logits)[0]


def gaussian_kl(loc_p, scale_p, loc_q, scale_q):
    """KL(p || q) of diagonal Gaussians, summed over the last axis. tanh is a bijection, so this is
    also the KL of the squashed policies."""
    return jnp.sum(jnp.log(scale_q / scale_p) + (scale_p**2 + (loc_p - loc_q) ** 2) / (2 * scale_q**2) - 0.5,
                   axis=-1)


# -- protagonist ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Protagonist:
    obs_size: int
    action_size: int
    policy_hidden: tuple[int, ...] = (256, 256)
    value_hidden: tuple[int, ...] = (256, 256)

    @property
    def _policy(self):
        return MLP(tuple(self.policy_hidden) + (2 * self.action_size,))

    @property
    def _value(self):
        return MLP(tuple(self.value_hidden) + (1,))

    def init(self, key):
        kp, kv = jax.random.split(key)
        x = jnp.zeros((self.obs_size,))
        return {"policy": self._policy.init(kp, x), "value": self._value.init(kv, x)}

    def sample(self, params, obs, key):
        logits = self._policy.apply(params["policy"], obs)
        raw = gaussian_sample(logits, key)
        return jnp.tanh(raw), raw, gaussian_log_prob(logits, raw)

    def log_prob_entropy(self, params, obs, raw, noise=None):
        """log pi(raw) and the entropy (see `policy_entropy`; ``noise``: N(0, 1) of raw's shape)."""
        logits = self._policy.apply(params["policy"], obs)
        return gaussian_log_prob(logits, raw), policy_entropy(logits, noise)

    def mode(self, params, obs):
        return jnp.tanh(gaussian_mode(self._policy.apply(params["policy"], obs)))

    def distribution(self, params, obs, raw=None):
        """-> (loc, scale) of the Gaussian over raw actions (``raw`` is unused: one head)."""
        return _loc_scale(self._policy.apply(params["policy"], obs))

    def value(self, params, obs):
        return self._value.apply(params["value"], obs)[..., 0]


# -- adversaries ---------------------------------------------------------------------------------

class TwoHeadPolicy(nn.Module):
    """Shared trunk, a state-perturbation head, and an action head conditioned on a_bar_s."""

    hidden: Sequence[int]
    obs_size: int
    action_size: int

    def setup(self):
        self.trunk = MLP(tuple(self.hidden), activate_final=True)
        self.head_s = nn.Dense(2 * self.obs_size, kernel_init=nn.initializers.lecun_uniform())
        self.head_a = nn.Dense(2 * self.action_size, kernel_init=nn.initializers.lecun_uniform())

    def state_head(self, obs):
        f = self.trunk(obs)
        return f, self.head_s(f)

    def action_head(self, features, a_bar_s):
        return self.head_a(jnp.concatenate([features, a_bar_s], axis=-1))

    def __call__(self, obs, a_bar_s):
        f, logits_s = self.state_head(obs)
        return logits_s, self.action_head(f, a_bar_s)


@dataclass(frozen=True)
class Adversary:
    kind: str
    obs_size: int
    action_size: int
    hidden: tuple[int, ...] = (256, 256)
    value_hidden: tuple[int, ...] = (256, 256)
    target: str = "hybrid"
    """For kind 'random' only: obs, action or hybrid."""
    head_reduction: str = "mean"
    """For kind 'two_head' only: how the heads' log-probabilities and entropies combine, 'mean'
    (paper Eqs. 20-21) or 'sum' (the joint policy's)."""

    def __post_init__(self):
        if self.kind not in ADVERSARY_KINDS:
            raise ValueError(f"unknown adversary kind {self.kind!r}; valid: {ADVERSARY_KINDS}")
        if self.head_reduction not in HEAD_REDUCTIONS:
            raise ValueError(f"unknown head_reduction {self.head_reduction!r}; valid: {HEAD_REDUCTIONS}")

    @property
    def _head_weight(self) -> float:
        return 0.5 if self.head_reduction == "mean" else 1.0

    @property
    def learned(self) -> bool:
        return self.kind not in ("none", "random")

    @property
    def perturbs_obs(self) -> bool:
        """Whether a_bar_s can be non-zero (the protagonist may see anything but the true state)."""
        return self.kind not in ("none", "action") and not (self.kind == "random" and self.target == "action")

    @property
    def raw_size(self) -> int:
        return {"none": 0, "random": self.obs_size + self.action_size, "action": self.action_size,
                "obs": self.obs_size, "naive": self.obs_size + self.action_size,
                "two_head": self.obs_size + self.action_size}[self.kind]

    @property
    def _single(self):
        return MLP(tuple(self.hidden) + (2 * self.raw_size,))

    @property
    def _two(self):
        return TwoHeadPolicy(tuple(self.hidden), self.obs_size, self.action_size)

    @property
    def _value(self):
        return MLP(tuple(self.value_hidden) + (1,))

    def init(self, key):
        if not self.learned:
            return {}
        kp, kv = jax.random.split(key)
        x = jnp.zeros((self.obs_size,))
        if self.kind == "two_head":
            policy = self._two.init(kp, x, jnp.zeros((self.obs_size,)))
        else:
            policy = self._single.init(kp, x)
        return {"policy": policy, "value": self._value.init(kv, x)}

    def split(self, a):
        """A squashed raw vector -> (a_bar_s, a_bar_a), zeros for the parts not perturbed."""
        zs = jnp.zeros(a.shape[:-1] + (self.obs_size,), a.dtype)
        za = jnp.zeros(a.shape[:-1] + (self.action_size,), a.dtype)
        if self.kind == "action":
            return zs, a
        if self.kind == "obs":
            return a, za
        if self.kind == "none":
            return zs, za
        a_s, a_a = a[..., : self.obs_size], a[..., self.obs_size:]
        if self.kind == "random" and self.target == "obs":
            a_a = za
        if self.kind == "random" and self.target == "action":
            a_s = zs
        return a_s, a_a

    def sample(self, params, obs, key):
        """-> (a_bar_s, a_bar_a, raw, log_prob)."""
        batch = obs.shape[:-1]
        if self.kind == "none":
            raw = jnp.zeros(batch + (0,), obs.dtype)
            return (*self.split(raw), raw, jnp.zeros(batch, obs.dtype))
        if self.kind == "random":
            raw = jax.random.uniform(key, batch + (self.raw_size,), obs.dtype, -1.0, 1.0)
            return (*self.split(raw), raw, jnp.zeros(batch, obs.dtype))
        if self.kind == "two_head":
            ks, ka = jax.random.split(key)
            f, logits_s = self._two.apply(params["policy"], obs, method=TwoHeadPolicy.state_head)
            raw_s = gaussian_sample(logits_s, ks)
            a_s = jnp.tanh(raw_s)
            logits_a = self._two.apply(params["policy"], f, a_s, method=TwoHeadPolicy.action_head)
            raw_a = gaussian_sample(logits_a, ka)
            logp = self._head_weight * (gaussian_log_prob(logits_s, raw_s) + gaussian_log_prob(logits_a, raw_a))
            return a_s, jnp.tanh(raw_a), jnp.concatenate([raw_s, raw_a], -1), logp
        logits = self._single.apply(params["policy"], obs)
        raw = gaussian_sample(logits, key)
        return (*self.split(jnp.tanh(raw)), raw, gaussian_log_prob(logits, raw))

    def log_prob_entropy(self, params, obs, raw, noise=None):
        """As Protagonist.log_prob_entropy; the two-head adversary's are the means (or, with
        head_reduction 'sum', the sums) over its heads."""
        if self.kind == "two_head":
            raw_s, raw_a = raw[..., : self.obs_size], raw[..., self.obs_size:]
            noise_s, noise_a = (None, None) if noise is None else (noise[..., : self.obs_size],
                                                                   noise[..., self.obs_size:])
            logits_s, logits_a = self._two.apply(params["policy"], obs, jnp.tanh(raw_s))
            w = self._head_weight
            logp = w * (gaussian_log_prob(logits_s, raw_s) + gaussian_log_prob(logits_a, raw_a))
            ent = w * (policy_entropy(logits_s, noise_s) + policy_entropy(logits_a, noise_a))
            return logp, ent
        logits = self._single.apply(params["policy"], obs)
        return gaussian_log_prob(logits, raw), policy_entropy(logits, noise)

    def distribution(self, params, obs, raw):
        """-> (loc, scale) of the Gaussian over the whole raw vector (learned kinds only). The
        two-head action head's is conditioned on tanh of ``raw``'s state part, as in the rollout."""
        if self.kind == "two_head":
            logits_s, logits_a = self._two.apply(params["policy"], obs, jnp.tanh(raw[..., : self.obs_size]))
            (loc_s, scale_s), (loc_a, scale_a) = _loc_scale(logits_s), _loc_scale(logits_a)
            return jnp.concatenate([loc_s, loc_a], -1), jnp.concatenate([scale_s, scale_a], -1)
        return _loc_scale(self._single.apply(params["policy"], obs))

    def mode(self, params, obs, key=None):
        """Deterministic perturbation (the means); a random adversary stays random (needs key)."""
        batch = obs.shape[:-1]
        if self.kind == "none":
            return self.split(jnp.zeros(batch + (0,), obs.dtype))
        if self.kind == "random":
            return self.sample(params, obs, key)[:2]
        if self.kind == "two_head":
            f, logits_s = self._two.apply(params["policy"], obs, method=TwoHeadPolicy.state_head)
            a_s = jnp.tanh(gaussian_mode(logits_s))
            logits_a = self._two.apply(params["policy"], f, a_s, method=TwoHeadPolicy.action_head)
            return a_s, jnp.tanh(gaussian_mode(logits_a))
        return self.split(jnp.tanh(gaussian_mode(self._single.apply(params["policy"], obs))))

    def value(self, params, obs):
        return self._value.apply(params["value"], obs)[..., 0]
