"""Carried state keeps its types across calls, so no jitted program compiles twice.

Playground's CheetahRun reset returns `data.time` as a Python float (weak inside jit) while step
returns a float32 array; before `envs.strong_types`, every run compiled its iteration twice and
the H100 benchmark counted the second compile as training time (CheetahRun at 0.05x its floor).
"""

import jax
import pytest

from asabench import tasks
from asabench.envs import TaskEnv


def _types(tree):
    return [(jax.tree_util.keystr(p), x.shape, x.dtype, x.weak_type)
            for p, x in jax.tree_util.tree_leaves_with_path(tree)]


@pytest.mark.parametrize("task", ["PendulumSwingup", "CheetahRun", "FingerSpin"])
def test_reset_and_step_agree_on_types(task):
    env = TaskEnv(tasks.load_env(task, "jax"), 1, 1000)
    s0 = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    s1 = jax.eval_shape(lambda s: env.step(s, jax.numpy.zeros(env.action_size))[0], s0)
    # The rollout selects between reset and stepped states leaf by leaf, so a strong reset leaf
    # keeps the carried state strong even where step's own output is weak (Pendulum's reward).
    assert [t[:3] for t in _types(s0)] == [t[:3] for t in _types(s1)]
    assert [t[0] for t in _types(s0) if t[3]] == [], "weakly typed leaves in the reset state"


def test_iteration_returns_the_types_it_takes(tiny):
    from asabench.trainer import make_train, seed_keys

    trainer = make_train(tiny(method="asa", eta=0.1, kappa=0.1))
    state = jax.eval_shape(trainer.init_seeds, seed_keys(range(2)))
    out = jax.eval_shape(trainer.iterate, state, trainer.phase(0))[0]
    assert _types(state) == _types(out)
