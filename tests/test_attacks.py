"""Attacks stay inside their budgets, zero budgets are exact identities, and grids are idempotent."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asabench import evaluation, tasks
from asabench.attacks import AttackError, get_attack
from asabench.attacks.whitebox import WhiteBoxAdversary
from asabench.envs import TaskEnv
from asabench.networks import Adversary, Protagonist
from asabench.normalizer import init_stats, update_stats
from asabench.ppo import PlayerState
from asabench.rollout import Game

D_S, D_A = 5, 1  # CartpoleBalance: a dense reward, so returns differ when actions do


def _players(kind, target="hybrid", seed=0):
    key = jax.random.PRNGKey(seed)
    prot_net = Protagonist(D_S, D_A, (16,), (16,))
    if kind == "whitebox":
        adv_net = WhiteBoxAdversary("mad", prot_net, D_S, D_A, random_action=True, steps=3)
    else:
        adv_net = Adversary(kind, D_S, D_A, (16,), (16,), target=target)
    stats = update_stats(init_stats(D_S), jax.random.normal(key, (64, D_S)) * 2.0 + 0.5)
    prot = PlayerState(prot_net.init(key), None, stats)
    adv_params = {} if kind == "whitebox" else adv_net.init(jax.random.fold_in(key, 1))
    adv = PlayerState(adv_params, None, stats if kind != "whitebox" else init_stats(D_S))
    return prot_net, adv_net, prot, adv


def _env():
    return TaskEnv(tasks.load_env("CartpoleBalance"), action_repeat=2, episode_length=80)


def _whitebox_state(prot, kappa):
    return PlayerState({"victim": {"params": prot.params, "stats": prot.stats}, "kappa": kappa}, None, init_stats(D_S))


@pytest.mark.parametrize("kind,target", [("random", "obs"), ("random", "action"), ("random", "hybrid"),
                                         ("action", "hybrid"), ("obs", "hybrid"), ("naive", "hybrid"),
                                         ("two_head", "hybrid"), ("whitebox", "hybrid")])
def test_every_attack_stays_inside_its_budget_at_every_step(kind, target):
    env = _env()
    prot_net, adv_net, prot, adv = _players(kind, target)
    eta, kappa = 0.2, 0.15
    if kind == "whitebox":
        adv = _whitebox_state(prot, kappa)
    game = Game(env, prot_net, adv_net, eta, kappa)

    @jax.jit
    def trace(key):
        state = jax.vmap(env.reset)(jax.random.split(key, 4))

        def step(state, k):
            fields, env_action = game.act(prot, adv, state.obs, k)
            nxt, *_ = jax.vmap(env.step)(state, env_action)
            return nxt, (state.obs, fields["obs_p"], jnp.tanh(fields["raw_p"]), env_action)

        return jax.lax.scan(step, state, jax.random.split(key, env.episode_steps))[1]

    obs, obs_p, action, env_action = map(np.asarray, trace(jax.random.PRNGKey(3)))
    assert np.all(np.abs(obs_p - obs) <= kappa * np.abs(obs) + 1e-6)
    assert np.all(np.abs(env_action - action) <= eta + 1e-6) and np.all(np.abs(env_action) <= 1.0)
    moved_obs, moved_act = np.abs(obs_p - obs).max(), np.abs(env_action - action).max()
    expect_obs = kind in ("obs", "naive", "two_head", "whitebox") or target in ("obs", "hybrid") and kind == "random"
    expect_act = kind in ("action", "naive", "two_head", "whitebox") or target in ("action", "hybrid") and kind == "random"
    assert (moved_obs > 1e-4) == expect_obs, moved_obs
    assert (moved_act > 1e-4) == expect_act, moved_act


@pytest.mark.parametrize("kind", ["random", "two_head", "whitebox"])
def test_zero_budget_attack_gives_exactly_the_clean_return(kind):
    env = _env()
    prot_net, adv_net, prot, adv = _players(kind)
    if kind == "whitebox":
        adv = _whitebox_state(prot, 0.0)
    _, none_net, _, none_adv = _players("none")
    key = jax.random.PRNGKey(7)
    clean = evaluation.episode_returns(Game(env, prot_net, none_net, 0.0, 0.0), prot, none_adv, key, 6)
    zero = evaluation.episode_returns(Game(env, prot_net, adv_net, 0.0, 0.0), prot, adv, key, 6)
    np.testing.assert_array_equal(np.asarray(clean), np.asarray(zero))
    # ...and a real budget changes the returns (so this comparison can fail).
    if kind == "whitebox":
        adv = _whitebox_state(prot, 0.5)
    hit = evaluation.episode_returns(Game(env, prot_net, adv_net, 0.5, 0.5), prot, adv, key, 6)
    assert not np.array_equal(np.asarray(clean), np.asarray(hit))


def test_attack_names_and_budgets_are_validated():
    with pytest.raises(AttackError, match="valid attacks"):
        get_attack("fgsm")
    with pytest.raises(AttackError, match="valid targets"):
        get_attack("random", "both")
    from asabench.attacks import check_budgets

    with pytest.raises(AttackError, match="observations only"):
        check_budgets(get_attack("obs"), 0.1, 0.1)
    with pytest.raises(AttackError, match="out of range"):
        check_budgets(get_attack("hybrid"), -0.1, 0.1)


def test_grid_is_idempotent_and_scales_change_dynamics(registry):
    from asabench import runner
    from conftest import tiny_config

    (run_id,) = runner.train(tiny_config(env="CartpoleBalance", method="ppo"), [0], registry, progress=False, log=lambda *_: None)
    cells = [evaluation.EvalCell(run_id, "none", episodes=3),
             evaluation.EvalCell(run_id, "none", mass_scale=2.0, episodes=3),
             evaluation.EvalCell(run_id, "random-hybrid", 0.1, 0.1, episodes=3)]
    ids = evaluation.evaluate_cells(registry, cells, log=lambda *_: None)
    assert len(set(ids)) == 3 and len(registry.find_evaluations()) == 3
    rows = {r["eval_id"]: r for r in registry.find_evaluations()}
    first = [rows[i]["created"] for i in ids]
    assert evaluation.evaluate_cells(registry, cells, log=lambda *_: None) == ids  # reused, not recomputed
    assert [registry.get_evaluation(i)["created"] for i in ids] == first
    clean, heavy = registry.get_evaluation(ids[0]), registry.get_evaluation(ids[1])
    assert len(clean["returns"]) == 3
    assert clean["returns"] != heavy["returns"]  # a doubled mass changes the episode
    with pytest.raises(AttackError, match="attacker"):
        evaluation.evaluate_cells(registry, [evaluation.EvalCell(run_id, "hybrid", 0.1, 0.1)], log=lambda *_: None)


class _StubPolicies:
    """PolicyCache stand-in: each run id -> (config, policy, description), nothing loaded from disk."""

    def __init__(self, runs):
        self.runs = runs

    def get(self, run_id):
        return self.runs[run_id]


def _stored(env, method, eta, kappa, d_s=D_S, d_a=D_A):
    from conftest import tiny_config

    cfg = tiny_config(env=env, method=method, eta=eta, kappa=kappa)
    player = {"params": {}, "stats": init_stats(d_s)}
    return cfg, {"protagonist": player, "adversary": player}, {"obs_size": d_s, "action_size": d_a}


def test_an_adversary_is_used_only_where_it_can_attack():
    """A co-trained adversary only at the budgets its method perturbs; a learned attacker only on its own task."""
    prot_net = Protagonist(D_S, D_A, (16,), (16,))
    runs = {"nr-run": _stored("CartpoleBalance", "nr", 0.1, 0.0), "asa-run": _stored("CartpoleBalance", "asa", 0.1, 0.1),
            "pend-atk": _stored("PendulumSwingup", "asa", 0.1, 0.1, d_s=3)}
    policies = _StubPolicies(runs)
    cfg = runs["nr-run"][0]

    def adversary(cell):
        return evaluation._adversary_for(cell, cfg, policies, D_S, D_A, prot_net)[0]

    assert adversary(evaluation.EvalCell("nr-run", "co-trained", 0.2, 0.0)).kind == "action"
    with pytest.raises(AttackError, match=r"cannot use kappa=0.1; it perturbs actions \(eta\) only"):
        adversary(evaluation.EvalCell("nr-run", "co-trained", 0.2, 0.1))
    assert adversary(evaluation.EvalCell("nr-run", "hybrid", 0.1, 0.1, "asa-run")).kind == "two_head"
    with pytest.raises(AttackError, match="trained on PendulumSwingup, but run nr-run is CartpoleBalance"):
        adversary(evaluation.EvalCell("nr-run", "hybrid", 0.1, 0.1, "pend-atk"))
