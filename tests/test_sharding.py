"""Several devices on one host: a sharded TrainState trains like the single-device one.

The multi-device test runs in a subprocess with 4 host (CPU) devices
(`--xla_force_host_platform_device_count=4`), since the device count is fixed when JAX starts.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

from asabench import sharding, trainer

TESTS = Path(__file__).resolve().parent

_SCRIPT = r"""
import json, sys
sys.path.insert(0, sys.argv[1])
import jax, jax.numpy as jnp, numpy as np
from conftest import tiny_config
from asabench import sharding, trainer

assert len(jax.devices()) == 4, jax.devices()
cfg = tiny_config(method="asa", eta=0.05, kappa=0.05)
assert cfg.num_envs % 4 == 0
tr = trainer.make_train(cfg)
seeds = [0, 1]

def run(place):
    state = tr.init_seeds(trainer.seed_keys(seeds))
    if place:
        state = sharding.place(state)
    for i in range(2):
        state, _ = tr.iterate(state, tr.phase(i))
    return state

one = run(False)
compiled_one = tr.compiled_programs()
four = run(True)
env_leaves = [x for x in jax.tree_util.tree_leaves((four.env_state, four.reset_pool)) if x.size]
leaves = lambda tree: [np.asarray(x) for x in jax.tree_util.tree_leaves(jax.device_get(tree)) if np.size(x)]
params = lambda s: leaves((s.protagonist.params, s.adversary.params, s.protagonist.stats, s.adversary.stats))
# Network parameters: absolute differences; observation statistics (sums of squares): relative.
diffs = [float(np.max(np.abs(a - b))) for a, b in zip(leaves((one.protagonist.params, one.adversary.params)),
                                                      leaves((four.protagonist.params, four.adversary.params)))]
rels = [float(np.max(np.abs(a - b) / np.maximum(np.abs(a), 1e-3))) for a, b in zip(params(one), params(four))]
np.testing.assert_allclose(np.concatenate([p.ravel() for p in params(four)]),
                           np.concatenate([p.ravel() for p in params(one)]), rtol=1e-4, atol=1e-5)
import inspect, re
from asabench import ppo
state = sharding.place(tr.init_seeds(trainer.seed_keys(seeds)))
hlo = tr._iterate.lower(state, np.int32(0), np.float32(0.05), np.float32(0.05)).compile().as_text()
hooked = "constrain_batch" in inspect.getsource(ppo.update)
all_reduces = len(re.findall(r"all-reduce(?:-start)?\(", hlo))

# constrain_batch on its own: a sharded batch, shuffled (a gather), then a mean under the seed vmap.
def loss(x, perm):
    mb = sharding.constrain_batch(x[perm].reshape((2, 4) + x.shape[1:]))
    return jnp.mean(mb ** 2, axis=(1, 2))
x = jnp.arange(2 * 8 * 3, dtype=jnp.float32).reshape(2, 8, 3)
perm = jnp.stack([jax.random.permutation(jax.random.PRNGKey(i), 8) for i in range(2)])
f = jax.jit(jax.vmap(loss))
xs = jax.device_put(x, jax.sharding.NamedSharding(sharding.active_mesh(), jax.sharding.PartitionSpec(None, "env")))
toy_hlo = f.lower(xs, perm).compile().as_text()
toy_diff = float(np.max(np.abs(np.asarray(f(xs, perm)) - np.asarray(jax.vmap(loss)(x, perm)))))

keys = jnp.stack([jax.random.PRNGKey(7), jax.random.PRNGKey(8)])
eval_one = np.asarray(tr.evaluate(one, keys))
eval_four = np.asarray(tr.evaluate(four, keys))
# The tiny policies' evaluation returns are all zero after two iterations, so the policies
# themselves are compared: their actions on the same observations.
probe = jnp.asarray(np.random.default_rng(0).normal(size=(5, tr.env.obs_size)), jnp.float32)
act = lambda s: np.asarray(jax.vmap(tr.protagonist.mode, in_axes=(0, None))(jax.device_get(s.protagonist.params), probe))
act_one, act_four = act(one), act(four)
print(json.dumps({
    "env_device_counts": sorted({len(x.sharding.device_set) for x in env_leaves}),
    "env_fully_replicated": sum(bool(x.sharding.is_fully_replicated) for x in env_leaves),
    "env_leaves": len(env_leaves),
    "param_device_counts": sorted({len(x.sharding.device_set) for x in jax.tree_util.tree_leaves(four.protagonist)}),
    "extra_programs": tr.compiled_programs() - compiled_one,
    "max_abs_diff": max(diffs), "max_rel_diff": max(rels),
    "eval_max_abs_diff": float(np.max(np.abs(eval_one - eval_four))),
    "action_max_abs_diff": float(np.max(np.abs(act_one - act_four))),
    "action_spread": float(np.std(act_one)),
    "describe": sharding.describe(four),
    "mesh_3_of_4_for_8_envs": len(sharding.mesh_for(8, jax.devices()[:3]).devices),
    "mesh_for_6_envs": len(sharding.mesh_for(6).devices),
    "mesh_for_7_envs": sharding.mesh_for(7) is None,
    "ppo_hooked": hooked, "iteration_all_reduces": all_reduces,
    "toy_all_reduces": len(re.findall(r"all-reduce(?:-start)?\(", toy_hlo)), "toy_diff": toy_diff,
}))
"""


@pytest.mark.slow
def test_four_devices_match_one_device():
    env = {**os.environ, "JAX_PLATFORMS": "cpu",
           "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()}
    proc = subprocess.run([sys.executable, "-c", _SCRIPT, str(TESTS)], env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    print(out)
    assert out["env_device_counts"] == [4]
    assert out["env_fully_replicated"] == 0, "env_state leaves should be split along the env axis"
    assert out["param_device_counts"] == [4]
    assert out["extra_programs"] == 1, "the sharded iteration should compile once (stable output shardings)"
    assert out["max_abs_diff"] < 1e-5 and out["max_rel_diff"] < 1e-4
    assert out["eval_max_abs_diff"] < 1e-3  # the sharded evaluation runs (its returns are 0 this early)
    assert out["action_spread"] > 1e-2 and out["action_max_abs_diff"] < 1e-4  # actions that vary, and agree
    assert out["describe"].startswith("4 devices (cpu): env_state+reset_pool sharded")
    # The hook in ppo.update keeps the minibatches split, so gradients are all-reduced (without it
    # XLA would replicate the whole update on every device: still correct, but no faster).
    assert out["ppo_hooked"] and out["iteration_all_reduces"] > 0
    assert out["toy_all_reduces"] > 0 and out["toy_diff"] < 1e-4
    assert out["mesh_3_of_4_for_8_envs"] == 2 and out["mesh_for_6_envs"] == 3 and out["mesh_for_7_envs"]


def test_one_device_returns_the_state_unchanged():
    leaf = jnp.zeros((2, 8, 3))
    state = trainer.TrainState(protagonist={"w": jnp.ones((2, 4))}, adversary={"w": jnp.ones((2, 4))},
                               env_state={"x": leaf}, reset_pool={"x": leaf}, key=jnp.zeros((2, 2), jnp.uint32),
                               iteration=jnp.zeros((2,), jnp.int32), last_return=jnp.zeros((2,)))
    assert sharding.place(state, devices=jax.devices()[:1]) is state
    assert sharding.describe(state).startswith("1 device")
    assert sharding.mesh_for(8, jax.devices()[:1]) is None
    if sharding.active_mesh() is None:  # nothing placed on several devices in this process
        tree = {"a": jnp.ones((4, 8))}
        assert sharding.constrain_batch(tree)["a"] is tree["a"]
