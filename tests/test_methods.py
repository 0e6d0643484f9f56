"""Every method trains at a tiny size and writes a checkpoint that loads; every paper task steps."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asabench import methods, runner, tasks
from asabench.config import ConfigError
from asabench.envs import TaskEnv
from asabench.networks import Adversary, Protagonist
from asabench.normalizer import init_stats
from asabench.ppo import PlayerState
from asabench.rollout import Game
from conftest import tiny_config

BUDGETS = {"ppo": (0, 0), "na": (0.05, 0.05), "nr": (0.05, 0), "atla": (0, 0.05), "nhybrid": (0.05, 0.05),
           "asa": (0.05, 0.05)}


@pytest.mark.parametrize("method", list(methods.METHODS))
def test_method_trains_and_checkpoint_loads(method, registry):
    eta, kappa = BUDGETS[method]
    cfg = tiny_config(method=method, eta=eta, kappa=kappa, num_timesteps=2 * 8 * 2 * 5 * 4)
    (run_id,) = runner.train(cfg, [0], registry, progress=False, log=lambda *_: None)
    run = registry.get_run(run_id)
    assert run["status"] == "completed" and run["method"] == method
    loaded, policy, desc = runner.load_policy(registry, run_id)
    assert loaded == cfg and desc["adversary"] == methods.METHODS[method].adversary
    assert registry.get_curve(run_id, "eval"), "no learning-curve points stored"


def test_task_defaults_use_registry_spelling():
    # checked against Playground's registry itself: check_task takes a KNOWN_TASKS name on trust
    real = set(tasks.available_tasks())
    assert set(tasks.TASK_DEFAULTS) <= real  # fails on a misspelt key such as PendulumSwingUp
    assert set(tasks.KNOWN_TASKS) == real  # `asabench tasks` lists KNOWN_TASKS as all of them
    for name in tasks.TASK_DEFAULTS:
        tasks.check_task(name)
    assert tiny_config().action_repeat == 4  # Pendulum's Table 1 override applies
    assert tiny_config(env="FingerSpin").discounting == 0.95


def test_unknown_names_are_rejected():
    with pytest.raises(ConfigError, match="valid tasks"):
        tasks.check_task("PendulumSwingUp")
    with pytest.raises(ConfigError, match="valid methods"):
        methods.get_method("rarl")
    with pytest.raises(ConfigError, match="budgets must lie"):
        tiny_config(method="asa", eta=-0.1)


@pytest.mark.parametrize("task", ["FingerSpin", "CheetahRun"])
def test_paper_task_steps_under_attack(task):
    """A cheaper check than training: reset and a few perturbed steps of the real task."""
    env = TaskEnv(tasks.load_env(task), action_repeat=1, episode_length=1000)
    d_s, d_a = env.obs_size, env.action_size
    assert (d_s, d_a) == {"FingerSpin": (9, 2), "CheetahRun": (17, 6)}[task]
    prot_net, adv_net = Protagonist(d_s, d_a, (8,), (8,)), Adversary("two_head", d_s, d_a, (8,), (8,))
    game = Game(env, prot_net, adv_net, eta=0.1, kappa=0.1)
    key = jax.random.PRNGKey(0)
    prot = PlayerState(prot_net.init(key), None, init_stats(d_s))
    adv = PlayerState(adv_net.init(key), None, init_stats(d_s))

    @jax.jit
    def steps(key):
        state = jax.vmap(env.reset)(jax.random.split(key, 2))

        def body(state, k):
            fields, action = game.act(prot, adv, state.obs, k)
            nxt, reward, term, trunc = jax.vmap(env.step)(state, action)
            return nxt, (reward, fields["obs_p"], state.obs)

        return jax.lax.scan(body, state, jax.random.split(key, 3))

    state, (rewards, obs_p, obs) = steps(key)
    assert np.all(np.isfinite(np.asarray(rewards))) and int(state.t[0]) == 3
    ratio_ok = np.abs(np.asarray(obs_p) - np.asarray(obs)) <= 0.1 * np.abs(np.asarray(obs)) + 1e-6
    assert ratio_ok.all()
