"""Environment wrappers: action repeat, a time limit kept apart from termination, episode returns.

The wrapper works on a single environment; callers vmap it. Auto-reset happens in the rollout,
which first records the true final observation (needed to bootstrap at a time limit).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class EnvState:
    inner: Any
    """The Playground state."""
    t: jnp.ndarray
    """Agent steps taken in this episode."""
    ep_return: jnp.ndarray
    """Sum of true (unscaled) rewards in this episode so far."""

    @property
    def obs(self):
        return self.inner.obs


class TaskEnv:
    def __init__(self, env, action_repeat: int, episode_length: int):
        self.env = env
        self.action_repeat = int(action_repeat)
        self.episode_steps = -(-int(episode_length) // self.action_repeat)

    # Playground answers observation_size by tracing reset (about a second on a CPU, per ask),
    # and networks, normalisers and adversaries each ask.
    @functools.cached_property
    def obs_size(self) -> int:
        return int(self.env.observation_size)

    @functools.cached_property
    def action_size(self) -> int:
        return int(self.env.action_size)

    def reset(self, key) -> EnvState:
        # Playground's CheetahRun reset leaves `data.time` weakly typed while `step` returns it
        # strongly typed; a carried state whose types change makes every jitted program that
        # takes it compile a second time (once per run, ~17 s on an H100). Strong types throughout.
        inner = strong_types(self.env.reset(key))
        return EnvState(inner=inner, t=jnp.zeros((), jnp.int32), ep_return=jnp.zeros((), jnp.float32))

    def step(self, state: EnvState, action):
        """-> (next state before any reset, summed reward, termination, truncation)."""

        def body(carry, _):
            inner, reward, done = carry
            nxt = self.env.step(inner, action)
            # A simulation that diverged (a NaN state, which Playground's DM Control tasks mark done)
            # ends its episode, and the step that diverged pays nothing: its reward is computed from
            # the NaN state, and dm_control's PhysicsError likewise ends an episode unpaid.
            diverged = ~jnp.all(jnp.isfinite(nxt.obs)) | ~jnp.isfinite(nxt.reward)
            reward = reward + jnp.where(done | diverged, 0.0, nxt.reward)
            return (nxt, reward, done | (nxt.done > 0) | diverged), None

        init = (state.inner, jnp.zeros((), jnp.float32), jnp.zeros((), bool))
        if self.action_repeat == 1:
            (inner, reward, term), _ = body(init, None)
        else:
            (inner, reward, term), _ = jax.lax.scan(body, init, None, length=self.action_repeat)
        t = state.t + 1
        trunc = (t >= self.episode_steps) & ~term
        nxt = EnvState(inner=inner, t=t, ep_return=state.ep_return + reward)
        return nxt, reward, term.astype(jnp.float32), trunc.astype(jnp.float32)


def strong_types(tree):
    """The same leaves as arrays with no weak types (a Python float leaf is weak inside jit)."""
    def strong(x):
        if isinstance(x, (bool, int, float)) or hasattr(x, "dtype"):
            x = jnp.asarray(x)
            return jax.lax.convert_element_type(x, x.dtype)
        return x

    return jax.tree_util.tree_map(strong, tree)


def select(done, on_done, otherwise):
    """Per-environment choice between two batched pytrees."""

    def pick(a, b):
        mask = done.reshape(done.shape + (1,) * (a.ndim - done.ndim)) > 0
        return jnp.where(mask, a, b)

    return jax.tree_util.tree_map(pick, on_done, otherwise)
