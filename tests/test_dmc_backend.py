"""The dm_control (C MuJoCo) evaluation backend: observation adapters, timing, rewards, evaluation.

Observed sim-to-sim agreement (asabench.dmc_checks.check_adapter / compare_trajectory):
- Same state, mjx.forward vs physics.forward(): every observation dimension and reward of the
  three paper tasks within 1.2e-7 (float32 rounding), except FingerSpin's two touch sensors
  (log1p of contact forces, which depend on the constraint solver): 6e-5 with Playground's
  model in C, up to 5e-2 with dm_control's own (200-iteration elliptic-cone) model. Reading C
  MuJoCo's forward through Playground's `_get_obs` (mjx.put_data) the touch values agree to 3e-8.
- Stepping with Playground's model (+pgmodel), same initial state and actions: Pendulum within
  1.2e-7 after 20 steps with identical rewards; FingerSpin within 1e-6 until the finger strikes
  the spinner (then contact amplifies it: 2e-2 after 20 steps at a constant 0.5 action);
  CheetahRun within 2.5e-5 (the 200 settling steps of its reset already differ by 5e-6).
  Whole evaluations of a trained Pendulum policy reproduce MJX's returns episode by episode.
- With dm_control's own model (the default backend): Pendulum drifts by 5e-3 to 1e-2 in 20 steps
  (dm_control keeps eulerdamp on), rewards identical; FingerSpin as above until contact, then
  0.6; CheetahRun differs by 2e-2 after settling and by a few units within 5 steps (solver
  iterations 100 vs 4, and contact), rewards within 2e-2 per step.
"""

import math
from dataclasses import replace

import jax
import numpy as np
import pytest

from asabench import dmc_backend as D
from asabench import dmc_checks as C
from asabench import tasks
from asabench.evaluation import EvalCell
from asabench.networks import Adversary, Protagonist
from asabench.normalizer import init_stats
from asabench.ppo import PlayerState
from conftest import tiny_config

PAPER = ("PendulumSwingup", "FingerSpin", "CheetahRun")


def test_task_table_names_real_tasks_in_both_suites():
    from dm_control import suite

    assert set(D.DMC_TASKS) == set(D.ADAPTERS)
    assert set(PAPER) <= set(D.DMC_TASKS)
    assert set(D.DMC_TASKS) <= set(tasks.available_tasks())
    for domain_task in D.DMC_TASKS.values():
        assert domain_task in suite.ALL_TASKS, domain_task


def test_the_dm_control_backend_prints_no_display_warning_on_a_headless_machine():
    # Nothing here renders; GLFW's "X11: The DISPLAY environment variable is missing" read like a failure.
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "MUJOCO_GL")}
    out = subprocess.run([sys.executable, "-c", "from asabench import dmc_backend as D; D.make_env('PendulumSwingup')"],
                         capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0 and "GLFW" not in out.stderr + out.stdout and "DISPLAY" not in out.stderr, out.stderr


@pytest.mark.parametrize("task", PAPER)
def test_adapter_matches_playground_observation(task):
    """Same random qpos/qvel/ctrl in Playground (mjx.forward) and dm_control (physics.forward())."""
    r = C.check_adapter(task, n_states=32, seed=0)
    err = r["obs_err"]
    assert r["dm_obs"].shape == (32, tasks.dims(task)[0])
    solver_dims = [7, 8] if task == "FingerSpin" else []  # touch: contact forces (MJX vs C solver)
    exact = np.delete(err, solver_dims)
    assert exact.max() <= 1e-5, err
    assert np.all(err[solver_dims] <= 1e-3), err
    assert r["reward_err"] <= 1e-5
    # dm_control's own model: identical kinematics, so the same mapping holds there too.
    native = C.check_adapter(task, n_states=32, seed=0, settings=D.DMCSettings())
    assert np.delete(native["obs_err"], solver_dims).max() <= 1e-5, native["obs_err"]
    if task == "FingerSpin":  # the mapping alone, touch included: C forward read by Playground's code
        c = C.check_adapter(task, n_states=32, seed=0, forward="c")
        assert c["obs_err"].max() <= 1e-5, c["obs_err"]
        assert np.any(c["pg_obs"][:, 7:] > 0), "no random state touched the spinner"


@pytest.mark.parametrize("task", PAPER)
def test_timing_matches_playground(task):
    ctrl_dt, sim_dt = D.playground_timing(task)
    for settings in (D.DMCSettings(), D.DMCSettings(pgmodel=True)):
        env = D.make_env(task, settings)
        assert math.isclose(env.control_timestep(), ctrl_dt)
        assert math.isclose(env.physics.timestep(), sim_dt)
    native = D.make_env(task, D.DMCSettings(dmtiming=True))
    assert math.isclose(native.control_timestep(), ctrl_dt)  # the policy's clock never changes
    # mjx.step's semantics unless asked: observations are Playground's function of the state.
    assert not D.make_env(task, D.DMCSettings()).physics.legacy_step
    assert D.make_env(task, D.parse_backend("dm_control+legacy")).physics.legacy_step


def test_pendulum_initial_states_rewards_and_dynamics_agree():
    from asabench.envs import TaskEnv

    task = "PendulumSwingup"
    # Initial states: the same keys give Playground's reset states.
    env = TaskEnv(tasks.load_env(task), 4, 40)
    keys = jax.random.split(jax.random.PRNGKey(7), 5)
    pg_obs = np.asarray(jax.jit(jax.vmap(env.reset))(keys).obs)
    for settings in (D.DMCSettings(), D.DMCSettings(pgmodel=True)):
        envs = D._POOL.get(task, settings, len(keys))
        dm_obs = np.stack([D.reset_env(e, task, settings, k, 0) for e, k in zip(envs, keys)])
        np.testing.assert_allclose(dm_obs, pg_obs, atol=1e-6)
    # Dynamics and rewards from one state under constant actions.
    actions = np.full((20, 1), 0.7)
    same = C.compare_trajectory(task, actions, settings=D.DMCSettings(pgmodel=True), seed=3)
    np.testing.assert_allclose(same["dm_obs"], same["pg_obs"], atol=1e-5)
    np.testing.assert_allclose(same["dm_reward"], same["pg_reward"], atol=1e-5)
    own = C.compare_trajectory(task, actions, settings=D.DMCSettings(), seed=3)
    assert np.abs(own["dm_obs"] - own["pg_obs"]).max() < 0.1  # observed ~2e-2: dm_control's own model
    assert abs(own["dm_reward"].sum() - own["pg_reward"].sum()) <= 2.0  # 0/1 rewards near the bound


def _random_players(task, seed=0):
    d_s, d_a = tasks.dims(task)
    prot_net = Protagonist(d_s, d_a, (16, 16), (16, 16))
    prot = PlayerState(prot_net.init(jax.random.PRNGKey(seed)), None, init_stats(d_s))
    return prot_net, prot, d_s, d_a


def test_zero_budget_random_attack_and_scales():
    """Cheetah gives dense rewards even to a random policy: a sharp check of the policy maths."""
    task = "CheetahRun"
    prot_net, prot, d_s, d_a = _random_players(task)
    none = Adversary("none", d_s, d_a)
    rand = Adversary("random", d_s, d_a, target="hybrid")
    adv = PlayerState({}, None, init_stats(d_s))
    key = jax.random.PRNGKey(3)
    # Sampled protagonist actions: the attacker must not shift the protagonist's keys either
    # (the deterministic case is covered through the registry below).
    kw = dict(action_repeat=1, episode_length=60, deterministic=False)

    def run(adversary, **extra):
        return D.dmc_episode_returns(task, prot_net, adversary, prot, adv, key, 3, **{**kw, **extra})

    clean = run(none)
    assert np.all(np.isfinite(clean)) and np.all(clean > 0)
    np.testing.assert_array_equal(run(rand, eta=0.0, kappa=0.0), clean)
    assert not np.array_equal(run(rand, eta=0.5, kappa=0.5), clean)
    heavy = run(none, mass_scale=2.0, damping_scale=0.5)
    assert not np.array_equal(heavy, clean)
    np.testing.assert_array_equal(run(none), clean)  # the pooled envs' scales do not leak


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from asabench import runner
    from asabench.registry import Registry

    registry = Registry(tmp_path_factory.mktemp("dmc") / "results")
    cfg = tiny_config(method="ppo")
    [run_id] = runner.train(cfg, [0], registry, progress=False, log=lambda *_: None)
    return registry, run_id, cfg


def test_evaluate_dmc_on_a_tiny_trained_policy(tiny_run):
    registry, run_id, cfg = tiny_run
    # 16 episodes: some start near upright, where Pendulum pays, so returns are not all zero and
    # the comparisons below can fail.
    n = 16
    cell = EvalCell(run_id, episodes=n, backend="dm_control")
    returns = D.evaluate_dmc(registry, cell, log=lambda *_: None)
    assert len(returns) == n
    assert all(np.isfinite(r) and 0.0 <= r <= cfg.episode_length for r in returns)
    assert max(returns) > 1.0
    [row] = registry.find_evaluations(run_id=run_id, backend="dm_control")
    assert row["returns"] == pytest.approx(returns) and row["device"] == "cpu:dm_control"
    # The random attackers' programs at zero budgets give exactly the clean returns (same initial
    # states, same policy); a large budget changes them. A zero-budget cell is not stored: it
    # would read as robustness.
    from asabench.attacks import AttackError
    from asabench.evaluation import PolicyCache, _key_for

    with pytest.raises(AttackError, match="perturbs nothing"):
        D.evaluate_dmc_cells(registry, [EvalCell(run_id, attack="random-obs", episodes=n, backend="dm_control")],
                             log=lambda *_: None)
    for attack, eta in (("random-hybrid", 0.5), ("random-obs", 0.0)):
        _, c, prot_net, adv_net, prot_state, adv_state = D._prepare(
            registry, EvalCell(run_id, attack, eta, 0.5, episodes=n, backend="dm_control"), PolicyCache(registry))
        zero = D.dmc_episode_returns(c.env, prot_net, adv_net, prot_state, adv_state, _key_for(run_id, n), n,
                                     action_repeat=c.action_repeat, episode_length=c.episode_length)
        np.testing.assert_array_equal(zero, returns)
    big = EvalCell(run_id, attack="random-hybrid", eta=0.5, kappa=0.5, episodes=n, backend="dm_control")
    logs = []
    D.evaluate_dmc_cells(registry, [cell, big], log=logs.append)
    assert len(logs) == 1  # the clean cell was already stored
    [row] = registry.find_evaluations(run_id=run_id, backend="dm_control", attack="random-hybrid", eta=0.5)
    assert row["returns"] != returns
    # Playground's model: the same MDP as training.
    pg = D.evaluate_dmc(registry, replace(cell, backend="dm_control+pgmodel"), log=lambda *_: None)
    assert len(pg) == n and all(0.0 <= r <= cfg.episode_length for r in pg)
    # ... so it reproduces MJX's evaluation episode by episode (same keys, same initial states).
    from asabench.evaluation import evaluate_cells

    evaluate_cells(registry, [EvalCell(run_id, episodes=n)], log=lambda *_: None)
    [mjx] = registry.find_evaluations(run_id=run_id, backend="mjx", attack="none")
    np.testing.assert_allclose(pg, mjx["returns"], atol=1e-3 * cfg.episode_length)
    assert mjx["diverged"] == 0 and row["diverged"] == 0  # both backends count their diverged episodes
    with pytest.raises(D.DMCError):
        D.evaluate_dmc(registry, replace(cell, backend="dm_control+warp"), log=lambda *_: None)
