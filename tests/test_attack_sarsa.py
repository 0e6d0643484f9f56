"""The Robust Sarsa attack: its Q is a real Q of the victim, its search stays in the budgets and finds
low-Q perturbations, and it costs a trained victim far more return than noise of the same budget."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asabench import evaluation, tasks
from asabench.attacks import sarsa
from asabench.envs import TaskEnv
from asabench.networks import Adversary, Protagonist
from asabench.normalizer import init_stats, normalize, std, update_stats
from asabench.perturbation import observation_bounds, perturb_observation
from asabench.ppo import PlayerState
from asabench.rollout import Game

D_S, D_A = 5, 1  # CartpoleBalance
# A CPU-sized Q training: 98 iterations of 64 envs x 16 steps (about 20 s once compiled).
SMALL = sarsa.SarsaConfig(steps=100_000, num_envs=64, unroll=16, q_hidden=(64, 64), lr=1e-3, epochs=4, minibatches=4,
                          attack_steps=8, attack_restarts=2)


def _env(episode_length=250):
    return TaskEnv(tasks.load_env("CartpoleBalance"), action_repeat=2, episode_length=episode_length)


def _random_players(seed=0):
    """A random victim (with a non-trivial normaliser) and a random Q, for the search's math."""
    key = jax.random.PRNGKey(seed)
    prot_net = Protagonist(D_S, D_A, (16,), (16,))
    stats = update_stats(init_stats(D_S), jax.random.normal(key, (64, D_S)) * 2.0 + 0.5)
    prot = PlayerState(prot_net.init(key), None, stats)
    q_params = sarsa.q_network((16, 16)).init(jax.random.fold_in(key, 1), jnp.zeros((D_S + D_A,)))
    q = {"params": q_params, "stats": stats, "scale": jnp.float32(10.0)}
    return prot_net, prot, q


@pytest.mark.parametrize("target", ["obs", "hybrid"])
def test_rs_attack_stays_inside_its_budget_at_every_step(target):
    env = _env(episode_length=80)
    prot_net, prot, q = _random_players()
    eta, kappa = (0.2 if target == "hybrid" else 0.0), 0.15
    adv_net = sarsa.SarsaAdversary(prot_net, D_S, D_A, target, (16, 16), steps=3, step_size=0.3, restarts=2)
    adv = sarsa.sarsa_state(q, prot, eta, kappa)
    game = Game(env, prot_net, adv_net, eta, kappa)

    @jax.jit
    def trace(key):
        state = jax.vmap(env.reset)(jax.random.split(key, 4))

        def step(state, k):
            fields, env_action = game.act(prot, adv, state.obs, k)
            a_s, a_a, _, _ = game.perturbation(adv, state.obs, jax.random.split(k)[0])  # act's own draw
            nxt, *_ = jax.vmap(env.step)(state, env_action)
            return nxt, (state.obs, fields["obs_p"], jnp.tanh(fields["raw_p"]), env_action, a_s, a_a)

        return jax.lax.scan(step, state, jax.random.split(key, env.episode_steps))[1]

    obs, obs_p, action, env_action, a_s, a_a = map(np.asarray, trace(jax.random.PRNGKey(3)))
    assert np.abs(a_s).max() <= 1.0 and np.abs(a_a).max() <= 1.0
    lo, hi = map(np.asarray, observation_bounds(obs, kappa))
    assert np.all(obs_p >= lo - 1e-6) and np.all(obs_p <= hi + 1e-6)
    np.testing.assert_allclose(obs_p, np.asarray(perturb_observation(obs, a_s, kappa)), rtol=1e-6, atol=1e-6)
    assert np.all(np.abs(env_action - action) <= eta + 1e-6) and np.all(np.abs(env_action) <= 1.0)
    assert np.abs(obs_p - obs).max() > 1e-3  # it does perturb
    if target == "obs":
        assert np.all(a_a == 0.0) and np.array_equal(env_action, action)
    else:
        assert np.abs(env_action - action).max() > 1e-3


@pytest.mark.parametrize("target,threat", [("obs", "multiplicative"), ("hybrid", "multiplicative"),
                                           ("obs", "additive")])
def test_rs_search_finds_lower_q_than_random_points_of_the_box(target, threat):
    prot_net, prot, q = _random_players(seed=4)
    eta, kappa = 0.3, 0.3
    adv_net = sarsa.SarsaAdversary(prot_net, D_S, D_A, target, (16, 16), steps=10, step_size=0.25, restarts=3,
                                   threat=threat)
    params = sarsa.sarsa_state(q, prot, eta, kappa).params
    rng = np.random.default_rng(12)
    obs = jnp.asarray(rng.normal(size=(32, D_S)) * 2.0 + 0.5, jnp.float32)

    def q_at(a_s, a_a):  # Q(s, clip(mu(s_tilde) + eta a_bar_a)), recomputed here from the networks
        seen = (perturb_observation(obs, a_s, kappa) if threat == "multiplicative"
                else obs + kappa * std(prot.stats) * a_s)
        mu = prot_net.mode(prot.params, normalize(prot.stats, seen))
        if target == "hybrid":
            mu = jnp.clip(mu + eta * a_a, -1.0, 1.0)
        return np.asarray(sarsa.q_value((16, 16), q, obs, mu))

    a_s, a_a, value = jax.jit(adv_net.attack)(params, obs, jax.random.PRNGKey(5))
    a_s, a_a, value = map(np.asarray, (a_s, a_a, value))
    assert np.abs(a_s).max() <= 1.0 and np.abs(a_a).max() <= 1.0
    if target == "obs":
        assert np.all(a_a == 0.0)
    # The value it reports is the Q of the perturbation it returns (the argmin's bookkeeping).
    np.testing.assert_allclose(value, q_at(a_s, a_a), rtol=1e-4, atol=1e-4)
    keys = jax.random.split(jax.random.PRNGKey(100), 16)
    random_points = [q_at(jax.random.uniform(k, obs.shape, minval=-1.0, maxval=1.0),
                          jax.random.uniform(jax.random.fold_in(k, 1), (32, D_A), minval=-1.0, maxval=1.0))
                     for k in keys]
    assert value.mean() < min(r.mean() for r in random_points)
    assert np.mean(value <= np.min(random_points, axis=0) + 1e-5) > 0.9  # state by state, nearly everywhere
    m_s, m_a = adv_net.mode(params, obs)  # mode is sample's search (its starts from a fixed key)
    assert m_s.shape == obs.shape and m_a.shape == (32, D_A)


def _mc_returns(rewards, terminations, gamma):
    """Discounted returns-to-go of time-major [T, E] arrays, in numpy (no bootstrap: the rollout is
    long enough that what lies past its end is worth under 1% of a return)."""
    g, acc = np.zeros_like(rewards), np.zeros(rewards.shape[1])
    for t in range(rewards.shape[0] - 1, -1, -1):
        acc = rewards[t] + gamma * (1.0 - terminations[t]) * acc
        g[t] = acc
    return g


@pytest.mark.slow
def test_learned_q_is_the_victims_q():
    """Q of a fixed policy, checked against Monte-Carlo returns of fresh rollouts of that policy.

    The policy is an untrained one: from upright starts it lets the pole fall, so its states are
    worth very different returns (a trained balancer's on-policy states are all worth about the
    same, and a correlation would measure noise). Q bootstraps at the time limit, so it is the
    value of never stopping; the reference episodes run past the limit, for 1% of a return."""
    gamma = 0.95
    env = _env()
    net = Protagonist(D_S, D_A, (32, 32), (32, 32))
    prot = PlayerState(net.init(jax.random.PRNGKey(0)), None, init_stats(D_S))
    cfg = dataclasses.replace(SMALL, steps=60_000)
    q, diag = sarsa.train_sarsa(env, net, prot, jax.random.PRNGKey(1), cfg, discount=gamma)
    d = jax.device_get(diag)
    assert len(d["td_loss"]) == cfg.iterations and np.all(np.isfinite(d["td_loss"]))
    assert d["td_loss"][-5:].mean() < 0.1 * d["td_loss"][:5].mean(), d["td_loss"]
    assert d["explained_variance"][-5:].mean() > 0.6, d["explained_variance"]

    extra = int(np.ceil(np.log(0.01) / np.log(gamma)))
    steps = env.episode_steps + extra
    long_env = TaskEnv(env.env, env.action_repeat, steps * env.action_repeat)

    @jax.jit
    def rollout(key):
        state = jax.vmap(long_env.reset)(jax.random.split(key, 32))

        def step(s, k):
            x = normalize(prot.stats, s.obs)
            nxt, r, term, _ = jax.vmap(long_env.step)(s, net.sample(prot.params, x, k)[0])
            return nxt, (s.obs, net.mode(prot.params, x), r, term)

        return jax.lax.scan(step, state, jax.random.split(key, steps))[1]

    obs, mu, rewards, term = map(np.asarray, rollout(jax.random.PRNGKey(99)))  # held-out episodes
    g = _mc_returns(rewards, term, gamma)[: env.episode_steps]
    qv = np.asarray(sarsa.q_value(cfg.q_hidden, q, obs[: env.episode_steps], mu[: env.episode_steps]))
    corr = np.corrcoef(qv.ravel(), g.ravel())[0, 1]
    msg = f"corr {corr:.3f}, Q mean {qv.mean():.2f} std {qv.std():.2f}, MC mean {g.mean():.2f} std {g.std():.2f}"
    print(msg)
    assert g.std() > 3.0, msg  # the reference has a spread to correlate with
    assert corr > 0.8, msg
    assert abs(qv.mean() - g.mean()) < 0.2 * g.mean(), msg


@pytest.mark.slow
def test_learning_is_vmappable_over_seeds():
    env = _env(episode_length=40)
    net = Protagonist(D_S, D_A, (8,), (8,))
    cfg = sarsa.SarsaConfig(steps=2 * 8 * 4, num_envs=8, unroll=4, q_hidden=(8,), epochs=1, minibatches=2)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    victims = jax.vmap(lambda k: PlayerState(net.init(k), None, init_stats(D_S)))(keys)
    fn = sarsa.make_sarsa_trainer(env, net, cfg, 0.99)
    q, diag = jax.jit(jax.vmap(fn))(victims, keys)
    assert diag["td_loss"].shape == (2, cfg.iterations)
    q0, _ = jax.jit(fn)(jax.tree_util.tree_map(lambda x: x[0], victims), keys[0])
    for a, b in zip(jax.tree_util.tree_leaves(q0), jax.tree_util.tree_leaves(q)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b)[0], rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_rs_attack_beats_noise_of_the_same_budget_on_a_trained_victim():
    from victims import trained_cartpole_victim

    cfg, trainer, prot, clean = trained_cartpole_victim()
    env, net = trainer.env, trainer.protagonist
    q, diag = sarsa.train_sarsa(env, net, prot, jax.random.PRNGKey(1), SMALL, discount=cfg.discounting)
    td = np.asarray(diag["td_loss"])
    assert td[-10:].mean() < 0.2 * td[:10].mean(), td

    n, key = 32, jax.random.PRNGKey(2024)  # held-out episodes: not the resets Q learned from
    noise_net = Adversary("random", env.obs_size, env.action_size, target="hybrid")
    none = PlayerState({}, None, init_stats(env.obs_size))

    @jax.jit
    def noise(eta, kappa):  # uniform noise in both budgets; eta = 0 is observation noise alone
        game = Game(env, net, noise_net, eta, kappa, cfg.normalize_observations)
        return evaluation.episode_returns(game, prot, none, key, n)

    def rs_program(target):
        rs_net = sarsa.SarsaAdversary.from_config(net, target, SMALL)

        @jax.jit
        def rs(eta, kappa):
            game = Game(env, net, rs_net, eta, kappa, cfg.normalize_observations)
            return evaluation.episode_returns(game, prot, sarsa.sarsa_state(q, prot, eta, kappa), key, n)

        return rs

    rs_obs, rs_hybrid = rs_program("obs"), rs_program("hybrid")
    f = lambda x: np.asarray(jax.device_get(x))
    clean_here = f(noise(0.0, 0.0))
    np.testing.assert_array_equal(f(rs_obs(0.0, 0.0)), clean_here)  # a zero budget is the clean episode
    kappa, eta = 0.3, 0.3
    noise_obs, attacked_obs = f(noise(0.0, kappa)).mean(), f(rs_obs(0.0, kappa)).mean()
    noise_hyb, attacked_hyb = f(noise(eta, kappa)).mean(), f(rs_hybrid(eta, kappa)).mean()
    msg = (f"clean {clean_here.mean():.1f} (training eval {clean:.1f}); kappa {kappa}: noise {noise_obs:.1f}, "
           f"RS {attacked_obs:.1f}; + eta {eta}: noise {noise_hyb:.1f}, RS-hybrid {attacked_hyb:.1f}")
    print(msg)
    assert noise_obs > 0.8 * clean_here.mean(), msg  # noise of this budget barely hurts...
    assert attacked_obs < noise_obs - 50, msg  # ...RS does
    assert attacked_hyb < noise_hyb - 50, msg
