"""PPO as pure functions, shared by both players: GAE, the clipped loss, the minibatch update.

GAE keeps truncation apart from termination: the bootstrap value V(s') is dropped only at a
termination, while any episode end (termination or time limit) cuts the lambda-recursion. The
caller supplies V(s') for the true successor (before any auto-reset), so a time limit
bootstraps from the state the episode actually reached.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from asabench import sharding
from asabench.normalizer import RunningStats


@struct.dataclass
class PlayerState:
    """One player's learnable state."""

    params: Any
    opt_state: Any
    stats: RunningStats


def compute_gae(rewards, values, next_values, terminations, dones, discount, lam):
    """Time-major [T, ...] inputs -> (advantages, value targets)."""
    deltas = rewards + discount * (1.0 - terminations) * next_values - values

    def body(acc, x):
        delta, done = x
        acc = delta + discount * lam * (1.0 - done) * acc
        return acc, acc

    _, adv = jax.lax.scan(body, jnp.zeros_like(values[0]), (deltas, dones), reverse=True)
    return adv, adv + values


def clipped_surrogate(log_prob, old_log_prob, advantages, epsilon):
    """-E[min(r A, clip(r, 1-eps, 1+eps) A)], r = exp(log_prob - old_log_prob)."""
    ratio = jnp.exp(log_prob - old_log_prob)
    unclipped = ratio * advantages
    clipped = jnp.clip(ratio, 1.0 - epsilon, 1.0 + epsilon) * advantages
    return -jnp.mean(jnp.minimum(unclipped, clipped))


def ppo_loss(params, batch, *, log_prob_entropy: Callable, value: Callable, clipping_epsilon: float,
             vf_cost: float, entropy_cost: float, normalize_advantage: bool):
    """Total loss for one minibatch; `batch` holds flat [N, ...] arrays (and `noise`, N(0, 1) draws of
    raw's shape, where the entropy is the squashed policy's sampled estimate)."""
    log_prob, entropy = log_prob_entropy(params, batch["obs"], batch["raw"], batch.get("noise"))
    adv = batch["advantages"]
    if normalize_advantage:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    policy_loss = clipped_surrogate(log_prob, batch["log_prob"], adv, clipping_epsilon)
    v = value(params, batch["obs"])
    value_loss = jnp.mean((v - batch["targets"]) ** 2)
    entropy_mean = jnp.mean(entropy)
    total = policy_loss + vf_cost * value_loss - entropy_cost * entropy_mean
    approx_kl = jnp.mean(batch["log_prob"] - log_prob)
    return total, {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": entropy_mean,
                   "approx_kl": approx_kl, "total_loss": total}


def make_optimizer(learning_rate: float, max_grad_norm: float) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), optax.adam(learning_rate))


def update(player: PlayerState, data: dict, key, *, optimizer, loss_fn: Callable, num_epochs: int,
           num_minibatches: int, entropy_noise: bool = False):
    """All epochs and minibatches over `data` ([N, T, ...] trajectories), in one traced program.

    Trajectories are shuffled as wholes, as brax does; advantages were computed beforehand.
    With `entropy_noise`, every epoch adds fresh N(0, 1) `noise` of `data["raw"]`'s shape, for the
    sampled entropy of the squashed policy (brax draws one per minibatch step).
    """
    n = jax.tree_util.tree_leaves(data)[0].shape[0]
    grad_fn = jax.grad(loss_fn, has_aux=True)

    def minibatch(carry, mb):
        params, opt_state = carry
        flat = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), mb)
        grads, metrics = grad_fn(params, flat)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        metrics["grad_norm"] = optax.tree.norm(grads)
        return (params, opt_state), metrics

    def epoch(carry, k):
        perm = jax.random.permutation(k, n)  # the noise key is folded off k, so the shuffle is entropy_noise's either way
        noisy = data if not entropy_noise else {
            **data, "noise": jax.random.normal(jax.random.fold_in(k, 1), data["raw"].shape, data["raw"].dtype)}
        shuffled = jax.tree_util.tree_map(
            lambda x: x[perm].reshape((num_minibatches, n // num_minibatches) + x.shape[1:]), noisy)
        # Keep minibatches split across devices (a no-op on one), so gradients are all-reduced.
        shuffled = sharding.constrain_batch(shuffled)
        return jax.lax.scan(minibatch, carry, shuffled)

    (params, opt_state), metrics = jax.lax.scan(
        epoch, (player.params, player.opt_state), jax.random.split(key, num_epochs))
    metrics = jax.tree_util.tree_map(jnp.mean, metrics)
    return player.replace(params=params, opt_state=opt_state), metrics
