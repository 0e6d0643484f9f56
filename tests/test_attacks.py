"""Attacks stay inside their budgets, zero budgets are exact identities, and grids are idempotent."""

import signal

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asabench import evaluation, interrupt, tasks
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
    # A zero-budget attack would be stored as an attack and read as robustness: refused by name.
    for name, need in (("mad", "kappa"), ("random-action", "eta"), ("random-hybrid", "eta or kappa"),
                       ("co-trained", "eta or kappa"), ("critic-hybrid", "eta or kappa")):
        with pytest.raises(AttackError, match=f"'{name}' at eta=0 kappa=0 perturbs nothing; give it a positive {need} "):
            check_budgets(get_attack(name), 0.0, 0.0)
    check_budgets(get_attack("none"), 0.0, 0.0)
    check_budgets(get_attack("random-hybrid"), 0.1, 0.0)  # one part of a hybrid is enough
    check_budgets(get_attack("co-trained"), 0.0, 0.1)


def test_a_grid_plans_each_cell_once_however_the_flags_name_it():
    from asabench import grids

    class Empty:
        def has_evaluation(self, spec):
            return False

    runs = [{"run_id": "a", "method": "ppo"}, {"run_id": "b", "method": "ppo"}]
    cells = [p.cell for p in grids.plan(Empty(), runs, ["none", "random-obs"], [0.1, 0.1], episodes=3,
                                        mass_scales=[0.5, 1, 2, 2], damping_scales=[1.0, 3])]
    per_run = {("none", 0.0, 1.0, 1.0), ("random-obs", 0.1, 1.0, 1.0), ("none", 0.0, 0.5, 1.0),
               ("none", 0.0, 2.0, 1.0), ("none", 0.0, 1.0, 3.0)}
    assert len(cells) == len(set(cells)) == 2 * len(per_run)
    for rid in ("a", "b"):
        assert {(c.attack, c.kappa, c.mass_scale, c.damping_scale) for c in cells if c.run_id == rid} == per_run


def test_grid_is_idempotent_and_scales_change_dynamics(registry, monkeypatch):
    from asabench import runner
    from conftest import swallowed_interrupt, tiny_config

    (run_id,) = runner.train(tiny_config(env="CartpoleBalance", method="ppo"), [0], registry, progress=False, log=lambda *_: None)
    cells = [evaluation.EvalCell(run_id, "none", episodes=3),
             evaluation.EvalCell(run_id, "none", mass_scale=2.0, episodes=3),
             evaluation.EvalCell(run_id, "random-hybrid", 0.1, 0.1, episodes=3)]
    # A Ctrl-C that something swallowed stops the grid before its next batch, and stores nothing.
    try:
        swallowed_interrupt(signal.SIGINT)
        with pytest.raises(KeyboardInterrupt):
            evaluation.evaluate_cells(registry, cells, log=lambda *_: None)
    finally:
        interrupt.clear()  # process-wide: a request left set would stop pytest itself later
    assert registry.find_evaluations() == []
    monkeypatch.setattr(evaluation, "_EXECUTABLES", {})  # count this grid's compiles alone
    logs = []
    ids = evaluation.evaluate_cells(registry, cells, log=logs.append)
    assert len(set(ids)) == 3 and len(registry.find_evaluations()) == 3
    # Two attack kinds (two rollout programs) share one reset program, all compiled in one go.
    assert [line for line in logs if line.startswith("compiled")][0].startswith("compiled 3 evaluation program(s)")
    assert sum(line.startswith("compiled") for line in logs) == 1
    # The grid's two programs (reset, then rollout) return what the one traceable function does.
    cfg, policy, desc = evaluation.PolicyCache(registry).get(run_id)
    prot_net = Protagonist(desc["obs_size"], desc["action_size"], cfg.policy_hidden_layer_sizes,
                           cfg.value_hidden_layer_sizes)
    game = Game(TaskEnv(tasks.load_env(cfg.env, cfg.impl), cfg.action_repeat, cfg.episode_length), prot_net,
                Adversary("none", desc["obs_size"], desc["action_size"]), 0.0, 0.0)
    prot = PlayerState(policy["protagonist"]["params"], None, policy["protagonist"]["stats"])
    none = PlayerState({}, None, init_stats(desc["obs_size"]))
    direct = jax.jit(lambda k: evaluation.episode_returns(game, prot, none, k, 3))(evaluation._key_for(run_id, 3))
    np.testing.assert_allclose(registry.get_evaluation(ids[0])["returns"], np.asarray(direct), rtol=1e-5, atol=1e-4)
    # Past the cap on kept executables, the ones a call still needs survive the clear-out.
    before = registry.get_evaluation(ids[0])["returns"]
    monkeypatch.setattr(evaluation, "_MAX_EXECUTABLES", 3)
    again = evaluation.evaluate_cells(registry, cells[:2] + [evaluation.EvalCell(run_id, "none", episodes=2)],
                                      force=True, log=lambda *_: None)  # 2 programs kept, 2 new
    assert again[0] == ids[0] and registry.get_evaluation(ids[0])["returns"] == before
    assert len(evaluation._EXECUTABLES) == 4
    rows = {r["eval_id"]: r for r in registry.find_evaluations()}
    first = [rows[i]["created"] for i in ids]
    assert evaluation.evaluate_cells(registry, cells, log=lambda *_: None) == ids  # reused, not recomputed
    assert [registry.get_evaluation(i)["created"] for i in ids] == first
    clean, heavy = registry.get_evaluation(ids[0]), registry.get_evaluation(ids[1])
    assert len(clean["returns"]) == 3
    assert clean["returns"] != heavy["returns"]  # a doubled mass changes the episode
    assert [registry.get_evaluation(i)["diverged"] for i in ids] == [0, 0, 0]  # counted, and none diverged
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


# ------------------------------------------------------------------ white-box objectives (math)
def _ref_kl(logits_p, logits_q, min_std=1e-3):
    """KL(p || q) of diagonal Gaussians, each logit vector (loc, pre-softplus scale), in numpy."""
    lp, lq = np.asarray(logits_p, np.float64), np.asarray(logits_q, np.float64)
    d = lp.shape[-1] // 2
    mp, mq = lp[..., :d], lq[..., :d]
    sp, sq = np.log1p(np.exp(lp[..., d:])) + min_std, np.log1p(np.exp(lq[..., d:])) + min_std
    return np.sum(np.log(sq / sp) + (sp**2 + (mp - mq) ** 2) / (2 * sq**2) - 0.5, axis=-1)


def test_gaussian_kl_closed_form_monte_carlo_and_zero_at_equality():
    from asabench.attacks.whitebox import gaussian_kl

    rng = np.random.default_rng(11)
    lp, lq = rng.normal(size=(6, 4)), rng.normal(size=(6, 4))
    got = np.asarray(gaussian_kl(jnp.asarray(lp, jnp.float32), jnp.asarray(lq, jnp.float32)))
    np.testing.assert_allclose(got, _ref_kl(lp, lq), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(gaussian_kl(jnp.asarray(lp), jnp.asarray(lp))), 0.0, atol=1e-6)
    assert np.all(got > 0)
    # E_p[log p(x) - log q(x)] by sampling, for one pair
    d = 2
    mp, sp = lp[0, :d], np.log1p(np.exp(lp[0, d:])) + 1e-3
    mq, sq = lq[0, :d], np.log1p(np.exp(lq[0, d:])) + 1e-3
    x = mp + sp * rng.normal(size=(400_000, d))
    logn = lambda x, m, s: -0.5 * ((x - m) / s) ** 2 - np.log(s) - 0.5 * np.log(2 * np.pi)  # noqa: E731
    mc = np.mean(np.sum(logn(x, mp, sp) - logn(x, mq, sq), axis=-1))
    assert mc == pytest.approx(got[0], rel=0.02, abs=2e-3)


@pytest.mark.parametrize("objective", ["mad", "critic"])
def test_white_box_search_improves_its_objective(objective):
    """From its random start, the projected sign-gradient search must move the objective the
    attacker's way (KL up for MAD, the victim's value down for the critic attack), further than
    random points of the same box."""
    from asabench.attacks.whitebox import gaussian_kl
    from asabench.normalizer import normalize
    from asabench.perturbation import perturb_observation

    from test_math import randomize_biases

    prot_net, _, prot, _ = _players("random")
    prot = prot.replace(params=randomize_biases(prot.params, 12))  # non-zero biases: a policy with some shape
    rng = np.random.default_rng(12)
    adv_net = WhiteBoxAdversary(objective, prot_net, D_S, D_A, steps=10)
    victim = {"params": prot.params, "stats": prot.stats}
    obs = jnp.asarray(rng.normal(size=(32, D_S)) * 2.0 + 0.5, jnp.float32)
    kappa, key = 0.2, jax.random.PRNGKey(5)

    def score(delta):  # per state: what the attacker maximises, computed here from the networks
        x0 = normalize(prot.stats, obs)
        x = normalize(prot.stats, perturb_observation(obs, delta, kappa))
        if objective == "mad":
            policy = lambda z: prot_net._policy.apply(prot.params["policy"], z)  # noqa: E731
            return np.asarray(gaussian_kl(policy(x0), policy(x)))
        return -np.asarray(prot_net.value(prot.params, x))

    start = jax.random.uniform(key, obs.shape, obs.dtype, -0.5, 0.5)  # the search's own start
    found = adv_net.attack(victim, obs, key, kappa)
    assert float(jnp.max(jnp.abs(found))) <= 1.0
    random_points = [score(jax.random.uniform(jax.random.PRNGKey(100 + i), obs.shape, obs.dtype, -1.0, 1.0))
                     for i in range(8)]
    assert score(found).mean() > score(start).mean()
    assert score(found).mean() > max(r.mean() for r in random_points)
    assert np.mean(score(found) >= score(start) - 1e-6) > 0.9  # state by state, nearly everywhere
