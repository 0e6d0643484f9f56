"""Running observation statistics (Chan et al.'s parallel mean/variance merge), brax-style.

Each player keeps its own: the protagonist normalises what it sees (the perturbed observation),
the adversary the true state. Statistics are updated once per iteration, after the rollout, and
only for a player that is learning, so a frozen victim keeps exactly the normaliser it had.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

STD_MIN = 1e-6
STD_MAX = 1e6


@struct.dataclass
class RunningStats:
    count: jnp.ndarray
    mean: jnp.ndarray
    m2: jnp.ndarray
    """Sum of squared deviations from the mean."""


def init_stats(size: int) -> RunningStats:
    return RunningStats(count=jnp.zeros((), jnp.float32), mean=jnp.zeros(size, jnp.float32),
                        m2=jnp.zeros(size, jnp.float32))


def update_stats(stats: RunningStats, batch: jnp.ndarray) -> RunningStats:
    """Merge a batch [..., size] into the statistics."""
    x = batch.reshape(-1, batch.shape[-1]).astype(jnp.float32)
    n = jnp.asarray(x.shape[0], jnp.float32)
    b_mean = x.mean(0)
    b_m2 = ((x - b_mean) ** 2).sum(0)
    total = stats.count + n
    delta = b_mean - stats.mean
    mean = stats.mean + delta * (n / total)
    m2 = stats.m2 + b_m2 + delta**2 * stats.count * n / total
    return RunningStats(count=total, mean=mean, m2=m2)


def std(stats: RunningStats) -> jnp.ndarray:
    var = stats.m2 / jnp.maximum(stats.count, 1.0)
    return jnp.where(stats.count > 0, jnp.clip(jnp.sqrt(var), STD_MIN, STD_MAX), 1.0)


def normalize(stats: RunningStats, x: jnp.ndarray, enabled: bool = True) -> jnp.ndarray:
    if not enabled:
        return x
    return (x - stats.mean) / std(stats)
