"""The observation threat models (multiplicative, the paper's and the default; additive, the
L-infinity ball scaled by the victim's per-feature std, as SA-PPO / ATLA) and the white-box PGD.

The default paths must stay bit-identical to the code that made the stored results: each is
compared here with a hand-written copy of the old computation.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asabench import evaluation
from asabench.attacks import whitebox
from asabench.attacks.whitebox import WhiteBoxAdversary, gaussian_kl
from asabench.envs import TaskEnv
from asabench.networks import Adversary, Protagonist
from asabench.normalizer import init_stats, normalize, std, update_stats
from asabench.perturbation import (THREAT_MODELS, check_threat, observation_bounds, perceived_observation,
                                   perturb_observation)
from asabench.ppo import PlayerState
from asabench.rollout import Game, seen_final

from test_math import randomize_biases
from test_wiring import StubEnv

D_S, D_A = 5, 1


def _victim(seed=0, hidden=(16,)):
    """A random protagonist with non-zero biases and statistics far from (0, 1), and the data they came from."""
    rng = np.random.default_rng(seed)
    data = rng.normal(size=(200, D_S)) * np.array([0.5, 3.0, 0.1, 2.0, 1.0]) + np.array([1.0, -2.0, 0.0, 0.5, 3.0])
    net = Protagonist(D_S, D_A, hidden, hidden)
    params = randomize_biases(net.init(jax.random.PRNGKey(seed)), seed)
    return net, PlayerState(params, None, update_stats(init_stats(D_S), jnp.asarray(data, jnp.float32))), data


def _obs(seed, n=48):
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.normal(size=(n, D_S)) * 2.0 + 0.5, jnp.float32)


def _stub_env():
    return TaskEnv(StubEnv(), action_repeat=1, episode_length=4)


def test_threat_models_are_checked_by_name():
    assert THREAT_MODELS == ("multiplicative", "additive")
    for t in THREAT_MODELS:
        assert check_threat(t) == t
    with pytest.raises(ValueError, match="valid: multiplicative, additive"):
        check_threat("l2")
    net, _, _ = _victim()
    with pytest.raises(ValueError, match="valid: multiplicative, additive"):
        Game(_stub_env(), net, Adversary("none", D_S, D_A), 0.0, 0.1, threat="relative")
    with pytest.raises(ValueError, match="valid: multiplicative, additive"):
        evaluation._rollout_program("CartpoleBalance", "jax", 2, 80, net, Adversary("none", D_S, D_A), True, "nope")
    # A white-box attacker must search the game's ball.
    with pytest.raises(ValueError, match="threat="):
        Game(_stub_env(), net, WhiteBoxAdversary("mad", net, D_S, D_A), 0.0, 0.1, threat="additive")
    Game(_stub_env(), net, WhiteBoxAdversary("mad", net, D_S, D_A, threat="additive"), 0.0, 0.1, threat="additive")
    # Old positional grid keys (bench_measure builds one) keep the multiplicative programs.
    key = evaluation.GridKey("CartpoleBalance", "jax", 2, 80, net, Adversary("none", D_S, D_A), 4, True)
    assert key.threat == "multiplicative" and key.rollout()[-1] == "multiplicative"


def test_additive_perturbation_matches_numpy_and_stays_in_its_ball():
    net, prot, data = _victim(1)
    rng = np.random.default_rng(2)
    obs = np.asarray(_obs(3))
    a_s = rng.uniform(-2.0, 2.0, size=obs.shape).astype(np.float32)  # beyond the box: clipped
    kappa = 0.3
    sigma = data.std(axis=0)  # numpy's population std of what the victim was trained on
    ref = obs + kappa * sigma * np.clip(a_s, -1.0, 1.0)
    game = Game(_stub_env(), net, Adversary("none", D_S, D_A), 0.0, kappa, threat="additive")
    got = np.asarray(game.perceive(prot, jnp.asarray(obs), jnp.asarray(a_s)))
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(game.observation_scale(prot)), sigma, rtol=1e-5)
    lo, hi = map(np.asarray, game.observation_bounds(prot, jnp.asarray(obs)))
    np.testing.assert_allclose(hi - lo, 2 * kappa * np.broadcast_to(sigma, obs.shape), rtol=1e-5)
    assert np.all(got >= lo - 1e-5) and np.all(got <= hi + 1e-5)
    # The corners of the box reach its bounds, and the ball is not relative: a zero feature moves too.
    np.testing.assert_allclose(np.asarray(game.perceive(prot, jnp.asarray(obs), jnp.ones_like(obs))), hi, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(game.perceive(prot, jnp.asarray(obs), -jnp.ones_like(obs))), lo, rtol=1e-6)
    zero = np.asarray(game.perceive(prot, jnp.zeros((1, D_S)), jnp.ones((1, D_S))))
    np.testing.assert_allclose(zero[0], kappa * sigma, rtol=1e-5)
    # normalize_observations off: the statistics stay empty and the ball is kappa in raw units.
    empty = prot.replace(stats=init_stats(D_S))
    np.testing.assert_array_equal(np.asarray(std(empty.stats)), np.ones(D_S, np.float32))
    np.testing.assert_allclose(np.asarray(game.perceive(empty, jnp.asarray(obs), jnp.asarray(a_s))),
                               obs + kappa * np.clip(a_s, -1.0, 1.0), rtol=1e-6, atol=1e-6)
    # kappa = 0 is the identity under both models.
    for threat in THREAT_MODELS:
        g0 = Game(_stub_env(), net, Adversary("none", D_S, D_A), 0.0, 0.0, threat=threat)
        np.testing.assert_array_equal(np.asarray(g0.perceive(prot, jnp.asarray(obs), jnp.asarray(a_s))), obs)


def test_multiplicative_is_bit_identical_to_the_old_formula():
    net, prot, _ = _victim(4)
    obs = _obs(5)
    a_s = jnp.asarray(np.random.default_rng(6).uniform(-1.5, 1.5, size=obs.shape), jnp.float32)
    kappa = jnp.float32(0.17)
    def old_formula(obs, a_s):  # the code of before, verbatim
        return obs * (1.0 + kappa * jnp.clip(a_s, -1.0, 1.0))

    old = old_formula(obs, a_s)
    game = Game(_stub_env(), net, Adversary("none", D_S, D_A), 0.0, kappa)
    assert game.threat == "multiplicative" and game.observation_scale(prot) is None
    for got in (perturb_observation(obs, a_s, kappa), perceived_observation(obs, a_s, kappa),
                game.perceive(prot, obs, a_s), game.perceive(None, obs, a_s)):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(old))
    # Compiled, XLA may fuse the formula (an FMA): the same program as the old formula's.
    np.testing.assert_array_equal(np.asarray(jax.jit(lambda o, a: game.perceive(prot, o, a))(obs, a_s)),
                                  np.asarray(jax.jit(old_formula)(obs, a_s)))
    old_lo = np.minimum(np.asarray(obs * (1.0 - kappa)), np.asarray(obs * (1.0 + kappa)))
    np.testing.assert_array_equal(np.asarray(observation_bounds(obs, kappa)[0]), old_lo)
    np.testing.assert_array_equal(np.asarray(game.observation_bounds(prot, obs)[0]), old_lo)


@pytest.mark.parametrize("threat", THREAT_MODELS)
def test_evaluation_action_and_seen_final_follow_the_threat_model(threat):
    """Against hand-computed references; the default game is bit-identical to the old code."""
    net, prot, _ = _victim(7)
    adv_net = Adversary("two_head", D_S, D_A, (8,), (8,))
    adv = PlayerState(adv_net.init(jax.random.PRNGKey(8)), None, prot.stats)
    obs, key = _obs(9, 16), jax.random.PRNGKey(10)
    eta, kappa = 0.2, 0.25
    env = _stub_env()
    game = Game(env, net, adv_net, eta, kappa, threat=threat)
    if threat == "multiplicative":
        assert game == Game(env, net, adv_net, eta, kappa)
    sigma = std(prot.stats)
    see = ((lambda o, a: o * (1.0 + kappa * jnp.clip(a, -1.0, 1.0))) if threat == "multiplicative"
           else (lambda o, a: o + kappa * sigma * jnp.clip(a, -1.0, 1.0)))
    k_a, _ = jax.random.split(key)
    a_s, a_a, _, _ = adv_net.sample(adv.params, normalize(adv.stats, obs), k_a)
    action = net.mode(prot.params, normalize(prot.stats, see(obs, a_s)))
    ref = jnp.clip(action + eta * jnp.clip(a_a, -1.0, 1.0), -1.0, 1.0)
    got = evaluation.evaluation_action(game, prot, adv, obs, key)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))
    assert np.asarray(jnp.abs(see(obs, a_s) - obs)).max() > 1e-3
    final = obs.reshape(4, 4, D_S)
    a_f = adv_net.sample(adv.params, normalize(adv.stats, final), key)[0]
    np.testing.assert_array_equal(np.asarray(seen_final(game, adv, final, key, prot)), np.asarray(see(final, a_f)))
    if threat == "multiplicative":  # the trainer's call, without the protagonist
        np.testing.assert_array_equal(np.asarray(seen_final(game, adv, final, key)), np.asarray(see(final, a_f)))
    else:
        with pytest.raises(ValueError, match="prot="):
            seen_final(game, adv, final, key)
    # act() (training and unroll) perceives the same way.
    fields, _ = game.act(prot, adv, obs, key)
    k_a, _ = jax.random.split(key)
    a_s = adv_net.sample(adv.params, normalize(adv.stats, obs), k_a)[0]
    np.testing.assert_array_equal(np.asarray(fields["obs_p"]), np.asarray(see(obs, a_s)))


def _old_attack(net, victim, obs, key, kappa, objective, steps=10, step_size=0.25):
    """The white-box search of before, verbatim (multiplicative only)."""
    x0 = normalize(victim["stats"], obs)
    logits0 = jax.lax.stop_gradient(net._policy.apply(victim["params"]["policy"], x0))

    def f(delta):
        x = normalize(victim["stats"], perturb_observation(obs, delta, kappa))
        if objective == "mad":
            return jnp.sum(gaussian_kl(logits0, net._policy.apply(victim["params"]["policy"], x)))
        return -jnp.sum(net.value(victim["params"], x))

    g = jax.grad(f)
    delta = jax.random.uniform(key, obs.shape, obs.dtype, -0.5, 0.5)

    def step(delta, _):
        return jnp.clip(delta + step_size * jnp.sign(g(delta)), -1.0, 1.0), None

    return jax.lax.scan(step, delta, None, length=steps)[0]


@pytest.mark.parametrize("objective", ["mad", "critic"])
def test_the_default_white_box_search_is_the_old_one(objective):
    net, prot, _ = _victim(11)
    victim = {"params": prot.params, "stats": prot.stats}
    obs, key, kappa = _obs(12, 32), jax.random.PRNGKey(13), jnp.float32(0.2)
    adv = WhiteBoxAdversary(objective, net, D_S, D_A)
    assert (adv.steps, adv.step_size, adv.restarts, adv.threat) == (10, 0.25, 1, "multiplicative")
    old = jax.jit(lambda o, k: _old_attack(net, victim, o, k, kappa, objective))(obs, key)
    np.testing.assert_array_equal(np.asarray(jax.jit(lambda o, k: adv.attack(victim, o, k, kappa))(obs, key)),
                                  np.asarray(old))
    # The general search with the default settings takes the same steps.
    same = jax.jit(lambda o, k: adv.search(victim, o, k, kappa)[0])(obs, key)
    np.testing.assert_allclose(np.asarray(same), np.asarray(old), atol=1e-6)


def _score(net, prot, obs, delta, kappa, objective, threat):
    """Per state, the attacker's objective, computed here from the networks."""
    sigma = np.asarray(std(prot.stats))
    seen = (obs * (1.0 + kappa * np.clip(delta, -1, 1)) if threat == "multiplicative"
            else obs + kappa * sigma * np.clip(delta, -1, 1))
    x, x0 = normalize(prot.stats, jnp.asarray(seen, jnp.float32)), normalize(prot.stats, jnp.asarray(obs))
    if objective == "mad":
        policy = lambda z: net._policy.apply(prot.params["policy"], z)  # noqa: E731
        return np.asarray(gaussian_kl(policy(x0), policy(x)))
    return -np.asarray(net.value(prot.params, x))


@pytest.mark.parametrize("threat", THREAT_MODELS)
@pytest.mark.parametrize("objective", ["mad", "critic"])
def test_the_portfolio_pgd_beats_the_old_search_within_its_budget(objective, threat):
    net, prot, _ = _victim(14, hidden=(32, 32))
    victim = {"params": prot.params, "stats": prot.stats}
    obs, key, kappa = _obs(15, 64), jax.random.PRNGKey(16), 0.2
    old = WhiteBoxAdversary(objective, net, D_S, D_A, threat=threat)
    strong = whitebox.portfolio_variant(objective, net, D_S, D_A, threat=threat)
    assert (strong.steps, strong.restarts, strong.step_size, strong.final_step_size) == (50, 8, 0.5, 0.05)
    np.testing.assert_allclose(strong.step_sizes()[[0, -1]], [0.5, 0.05], rtol=1e-6)
    assert np.all(np.diff(strong.step_sizes()) < 0)

    d_old = np.asarray(jax.jit(lambda o, k: old.attack(victim, o, k, kappa))(obs, key))
    d_new, value, path = jax.jit(lambda o, k: strong.search(victim, o, k, kappa, trace=True))(obs, key)
    d_new, value, path = map(np.asarray, (d_new, value, path))
    assert path.shape == (8, 50) + obs.shape
    o = np.asarray(obs)
    s_old = _score(net, prot, o, d_old, kappa, objective, threat)
    s_new = _score(net, prot, o, d_new, kappa, objective, threat)
    np.testing.assert_allclose(value, s_new, rtol=1e-4, atol=1e-5)  # the value it reports is its delta's
    msg = f"old {s_old.mean():.4f}, portfolio {s_new.mean():.4f}"
    assert s_new.mean() > s_old.mean(), msg
    assert np.mean(s_new >= s_old - 1e-5) >= 0.95, msg  # state by state, nearly everywhere
    # Each state keeps its own best restart: at least as good as every restart's last iterate there.
    last = np.stack([_score(net, prot, o, path[r, -1], kappa, objective, threat) for r in range(8)])
    assert np.all(s_new >= last.max(0) - 1e-5)
    assert len(np.unique(last.argmax(0))) > 1  # (so a per-batch choice would have lost somewhere)
    # Within the budget at every step of every restart, and at the end.
    game = Game(_stub_env(), net, strong, 0.0, kappa, threat=threat)
    lo, hi = map(np.asarray, game.observation_bounds(prot, obs))
    for d in (path.reshape((-1,) + obs.shape), d_new[None]):
        assert np.abs(d).max() <= 1.0
        seen = np.asarray(game.perceive(prot, jnp.asarray(obs)[None], jnp.asarray(d)))
        assert np.all(seen >= lo - 1e-5) and np.all(seen <= hi + 1e-5)


# Budgets where uniform noise barely hurts the shared victim (clean 243). On the CPU, 16 episodes
# (key 3) gave: multiplicative kappa 0.3: noise 218.9, old MAD 115.8, portfolio MAD 46.0, old critic
# 198.7, portfolio critic 187.5; additive kappa 0.1: noise 235.0, old MAD 191.5, portfolio MAD 94.8,
# old critic 214.5, portfolio critic 211.5.
KAPPA = {"multiplicative": 0.3, "additive": 0.1}


@pytest.mark.slow
@pytest.mark.parametrize("threat", THREAT_MODELS)
def test_the_portfolio_pgd_hurts_a_trained_victim_more_than_noise(threat):
    from victims import trained_cartpole_victim

    _, tr, prot, clean = trained_cartpole_victim()
    env, d_s, d_a = tr.env, tr.env.obs_size, tr.env.action_size
    kappa = KAPPA[threat]
    attackers = [Adversary("random", d_s, d_a, target="obs"),  # uniform noise in the same ball
                 WhiteBoxAdversary("mad", tr.protagonist, d_s, d_a, threat=threat),  # the original search
                 whitebox.portfolio_variant("mad", tr.protagonist, d_s, d_a, threat=threat),
                 whitebox.portfolio_variant("critic", tr.protagonist, d_s, d_a, threat=threat)]

    def returns(adv_net, key):
        game = Game(env, tr.protagonist, adv_net, 0.0, kappa, threat=threat)
        adv = (evaluation.whitebox_state(prot, kappa, d_s) if isinstance(adv_net, WhiteBoxAdversary)
               else PlayerState({}, None, init_stats(d_s)))
        return evaluation.episode_returns(game, prot, adv, key, 16).mean()

    all_returns = jax.jit(lambda key: jnp.stack([returns(a, key) for a in attackers]))
    noise, mad_old, mad, critic = map(float, jax.device_get(all_returns(jax.random.PRNGKey(3))))
    msg = (f"{threat} kappa={kappa}: clean {clean:.1f}, noise {noise:.1f}, old MAD {mad_old:.1f}, "
           f"portfolio MAD {mad:.1f}, portfolio critic {critic:.1f}")
    print(msg)
    assert clean > 200, msg
    assert noise > 0.8 * clean, msg  # noise of this budget barely hurts...
    assert mad < noise - 50, msg  # ...the portfolio search does,
    assert mad < mad_old - 20, msg  # and more than the original search
    assert critic < noise, msg
