"""Several devices on one host: shard a TrainState's environments across a device mesh.

`place(state)` puts a TrainState on a one-axis `jax.sharding.Mesh` (axis name ``"env"``) over
the visible devices (``jax.devices()``; restrict them with ``CUDA_VISIBLE_DEVICES``):

* every env-batched leaf, i.e. everything under ``state.env_state`` and ``state.reset_pool``
  (shape ``[S, E, ...]``: seeds, environments), is split along the environment axis (axis 1),
  ``E / D`` environments per device;
* everything else (both players' parameters, optimiser states and observation normalisers, the
  keys, the counters) is replicated on every device.

Nothing else changes: `Trainer.iterate` is still one ``jax.jit(jax.vmap(...))`` program, and jit
partitions it from the shardings of its inputs (GSPMD); no pmap, no hand-written collectives.
The rollout of each device's environments (the MJX physics, most of an iteration) runs on that
device. The iteration then flattens (unrolls, envs) into one trajectory axis and shuffles whole
trajectories into minibatches (a gather), which XLA partitions by all-gathering the trajectories.
What happens next depends on one hook in `ppo.update`:

* with ``shuffled = sharding.constrain_batch(shuffled)`` after the shuffle, each minibatch's
  trajectories are split across the devices again, so every mean over the minibatch (the PPO
  losses, the advantage normalisation) becomes a cross-device reduction that XLA inserts: each
  device computes the gradient of its share and an all-reduce averages the gradients, and the
  replicated parameters stay identical everywhere;
* without it, XLA runs the PPO update on the gathered batch on every device (replicated):
  correct, but only the rollout gets faster with more devices.

Either way the result equals the one-device run up to float reassociation (tests/test_sharding.py
compares 1 and 4 devices). How well it scales on real GPUs was not measured (no multi-GPU machine
was available); see docs/scaling.md.

The device count should divide ``num_envs``. When it does not, `place` uses the largest number
of the devices that does (``describe`` says so), rather than replicating the environments on
every device, which would do the same work D times.

With one device `place` returns the state unchanged, so single-GPU and CPU runs are untouched.
Inside a Ray task given one GPU (``num_gpus=1``), Ray sets ``CUDA_VISIBLE_DEVICES`` to that GPU,
so the same code shards nothing there.
"""

from __future__ import annotations

from typing import Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "env"
ENV_FIELDS = ("env_state", "reset_pool")

_ACTIVE: Mesh | None = None
"""The mesh of the latest `place` that sharded anything (this process's devices), for `constrain_batch`."""


def _num_envs(state) -> int | None:
    leaves = [x for f in ENV_FIELDS for x in jax.tree_util.tree_leaves(getattr(state, f))]
    sizes = {int(np.shape(x)[1]) for x in leaves if np.ndim(x) >= 2}
    return sizes.pop() if len(sizes) == 1 else None


def mesh_for(num_envs: int | None, devices: Sequence | None = None) -> Mesh | None:
    """The mesh `place` uses: the largest prefix of `devices` whose size divides `num_envs`.

    None when that is a single device (nothing to shard).
    """
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices)
    if num_envs:
        while n > 1 and num_envs % n:
            n -= 1
    else:
        n = 1
    if n <= 1:
        return None
    return Mesh(np.array(devices[:n]), (AXIS,))


def place(state, devices: Sequence | None = None):
    """`state` on a mesh over `devices` (default: all visible): environments split, the rest replicated.

    Returns `state` itself when there is one device (or no device count > 1 divides num_envs).
    """
    global _ACTIVE
    mesh = mesh_for(_num_envs(state), devices)
    if mesh is None:
        return state
    _ACTIVE = mesh
    env = NamedSharding(mesh, PartitionSpec(None, AXIS))
    rep = NamedSharding(mesh, PartitionSpec())

    # Zero-size leaves (MJX has some) stay replicated: XLA returns them so, and a leaf whose
    # sharding changed between iterations would make jit compile the iteration a second time.
    batched = lambda x: jax.device_put(x, env if np.ndim(x) >= 2 and np.size(x) else rep)  # noqa: E731
    replaced = {f: jax.tree_util.tree_map(batched, getattr(state, f)) for f in ENV_FIELDS}
    rest = {f: jax.tree_util.tree_map(lambda x: jax.device_put(x, rep), getattr(state, f))
            for f in state.__dataclass_fields__ if f not in ENV_FIELDS}
    return state.replace(**replaced, **rest)


def active_mesh() -> Mesh | None:
    """The mesh `place` last sharded a state over, or None (nothing sharded in this process)."""
    return _ACTIVE


def constrain_batch(tree, axis: int = 1):
    """Inside a traced program: split `axis` of every leaf across the active mesh's devices.

    For `ppo.update`, whose shuffled minibatches are ``[num_minibatches, trajectories, T, ...]``
    (per seed: it runs under the seed vmap, which leaves the seed axis alone). The identity when
    no state was placed on several devices, or where the axis does not divide evenly, so
    single-device programs are unchanged.
    """
    mesh = _ACTIVE
    if mesh is None:
        return tree
    spec = NamedSharding(mesh, PartitionSpec(*([None] * axis), AXIS))

    def one(x):
        if x.ndim <= axis or x.shape[axis] % mesh.size:
            return x
        return jax.lax.with_sharding_constraint(x, spec)

    return jax.tree_util.tree_map(one, tree)


def _kind(x) -> str:
    sharding = getattr(x, "sharding", None)
    if sharding is None or len(sharding.device_set) <= 1:
        return "single"
    if sharding.is_fully_replicated:
        return "replicated"
    return "sharded"


def describe(state) -> str:
    """One line for logs, e.g. '4 devices (gpu): env_state+reset_pool sharded on the env axis
    (104 of 104 non-empty leaves, 512 envs per device); 165 leaves replicated'."""
    leaves = jax.tree_util.tree_leaves(state)
    devices = set()
    for x in leaves:
        devices |= set(getattr(getattr(x, "sharding", None), "device_set", ()))
    platform = next(iter(devices)).platform if devices else "host"
    if len(devices) <= 1:
        return f"1 device ({platform}): not sharded"
    env_leaves = [x for f in ENV_FIELDS for x in jax.tree_util.tree_leaves(getattr(state, f)) if np.size(x)]
    kinds = [_kind(x) for x in leaves]
    sharded = sum(_kind(x) == "sharded" for x in env_leaves)
    replicated = sum(k == "replicated" for k in kinds)
    num_envs = _num_envs(state)
    per = f", {num_envs // len(devices)} envs per device" if num_envs else ""
    text = (f"{len(devices)} devices ({platform}): env_state+reset_pool sharded on the env axis "
            f"({sharded} of {len(env_leaves)} non-empty leaves{per}); {replicated} leaves replicated")
    visible = len(jax.devices())
    if len(devices) < visible:
        text += f"; num_envs {num_envs} is not divisible by the {visible} visible devices"
    return text
