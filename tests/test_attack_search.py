"""The gradient-free search attack: it hurts a trained victim more than noise of its budget, stays
inside the budget at every step, is a pure function of its key, and refuses what it cannot do."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asabench import evaluation
from asabench.attacks import search
from asabench.attacks.search import SearchAdversary, SearchConfig, search_attack
from asabench.networks import Adversary
from asabench.normalizer import init_stats
from asabench.perturbation import action_bounds, observation_bounds
from asabench.ppo import PlayerState
from asabench.rollout import Game

# One tiny search (one compiled program, shared by the tests below): 6 * 12 * 2 + 3 * 8 = 168 episodes.
TINY = SearchConfig(generations=6, population=12, episodes_per_candidate=2, finalists=3, final_episodes=8)
KAPPA = 0.3  # CartpoleBalance: uniform observation noise of 0.3 costs the trained victim about a tenth
SEARCH_KEY, EVAL_KEY = jax.random.PRNGKey(1), jax.random.PRNGKey(99)


@pytest.fixture(scope="module")
def attacked():
    from victims import trained_cartpole_victim

    cfg, tr, prot, clean = trained_cartpole_victim()
    state, diag = search_attack(tr.env, tr.protagonist, prot, 0.0, KAPPA, "obs", SEARCH_KEY, TINY,
                                normalize_observations=cfg.normalize_observations)
    return cfg, tr, prot, clean, state, diag


@pytest.mark.slow
def test_search_hurts_a_trained_victim_more_than_noise_of_the_same_budget(attacked):
    cfg, tr, prot, clean, state, diag = attacked
    env = tr.env
    noise = Game(env, tr.protagonist, Adversary("random", env.obs_size, env.action_size, target="obs"),
                 0.0, KAPPA, cfg.normalize_observations)
    found = Game(env, tr.protagonist, SearchAdversary("obs", env.obs_size, env.action_size), 0.0, KAPPA,
                 cfg.normalize_observations)

    @jax.jit
    def held_out(key):  # episodes the search never played (another key)
        return (evaluation.episode_returns(noise, prot, state, key, 32).mean(),
                evaluation.episode_returns(found, prot, state, key, 32).mean())

    r_noise, r_search = map(float, held_out(EVAL_KEY))
    selected = float(diag["selected_return"])
    msg = f"clean {clean:.1f}, noise {r_noise:.1f}, search {r_search:.1f} (selected {selected:.1f})"
    print(msg)
    assert clean > 200, msg
    assert r_noise > 0.8 * clean, msg  # noise of this budget barely hurts...
    assert r_search < r_noise - 50, msg  # ...the search does
    # The diagnostics: one entry per generation, and the episodes the config says it plays.
    for name in ("best_return", "mean_return", "center_return", "std"):
        assert diag[name].shape == (TINY.generations,), name
    assert np.all(np.asarray(diag["best_return"]) <= np.asarray(diag["mean_return"]) + 1e-4)
    assert diag["finalist_returns"].shape == (TINY.finalists,)
    assert diag["episodes"] == TINY.episodes == 6 * 12 * 2 + 3 * 8
    # An observation attack leaves the action rows at zero.
    assert np.all(np.asarray(state.params["W"])[env.obs_size:] == 0)
    assert np.all(np.asarray(state.params["b"])[env.obs_size:] == 0)
    assert np.abs(np.asarray(state.params["W"])[: env.obs_size]).max() > 0


@pytest.mark.slow
def test_search_is_a_function_of_its_key(attacked):
    cfg, tr, prot, _, state, diag = attacked
    again, diag2 = search_attack(tr.env, tr.protagonist, prot, 0.0, KAPPA, "obs", SEARCH_KEY, TINY,
                                 normalize_observations=cfg.normalize_observations)
    for x, y in zip(jax.tree_util.tree_leaves((state, diag)), jax.tree_util.tree_leaves((again, diag2))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    other, _ = search_attack(tr.env, tr.protagonist, prot, 0.0, KAPPA, "obs", jax.random.PRNGKey(2), TINY,
                             normalize_observations=cfg.normalize_observations)
    assert not np.array_equal(np.asarray(other.params["W"]), np.asarray(state.params["W"]))
    # Pure in (victim, budgets, key): it vmaps over keys (traced here, not compiled).
    one = lambda k: search_attack(tr.env, tr.protagonist, prot, 0.0, KAPPA, "obs", k, TINY)[0]  # noqa: E731
    shapes = jax.eval_shape(jax.vmap(one), jax.random.split(SEARCH_KEY, 2))
    assert shapes.params["W"].shape == (2,) + state.params["W"].shape


@pytest.mark.slow
@pytest.mark.parametrize("target", ["obs", "action", "hybrid"])
def test_a_search_attack_stays_inside_its_budget_at_every_step(attacked, target):
    cfg, tr, prot, _, state, _ = attacked
    env = tr.env
    eta, kappa = 0.2, 0.15
    # Large weights saturate tanh: the attack sits at the budget's corners, as a bang-bang one does.
    w = 50.0 * jax.random.normal(jax.random.PRNGKey(4), state.params["W"].shape)
    adv = PlayerState({"W": w, "b": jnp.ones_like(state.params["b"])}, None, prot.stats)
    game = Game(env, tr.protagonist, SearchAdversary(target, env.obs_size, env.action_size), eta, kappa,
                cfg.normalize_observations)

    @jax.jit
    def trace(key):
        start = jax.vmap(env.reset)(jax.random.split(key, 4))

        def step(s, k):
            fields, env_action = game.act(prot, adv, s.obs, k)
            a_s, a_a, _, _ = game.perturbation(adv, s.obs, k)
            nxt, *_ = jax.vmap(env.step)(s, env_action)
            return nxt, (s.obs, fields["obs_p"], jnp.tanh(fields["raw_p"]), env_action, a_s, a_a)

        return jax.lax.scan(step, start, jax.random.split(key, env.episode_steps))[1]

    obs, obs_p, action, env_action, a_s, a_a = map(np.asarray, trace(jax.random.PRNGKey(3)))
    assert np.abs(a_s).max() <= 1.0 and np.abs(a_a).max() <= 1.0
    lo, hi = map(np.asarray, observation_bounds(obs, kappa))
    assert np.all(obs_p >= lo - 1e-6) and np.all(obs_p <= hi + 1e-6)
    lo, hi = map(np.asarray, action_bounds(action, eta))
    assert np.all(env_action >= lo - 1e-6) and np.all(env_action <= hi + 1e-6)
    # The targeted parts move (by up to the whole budget), the others not at all.
    moved_obs, moved_act = np.abs(obs_p - obs).max(), np.abs(env_action - action).max()
    assert (moved_obs > 1e-4) == (target != "action"), moved_obs
    assert (moved_act > 1e-4) == (target != "obs"), moved_act
    if target != "action":
        assert np.abs(a_s).max() > 0.99


def test_targets_and_configs_are_validated():
    with pytest.raises(ValueError, match="valid targets: obs, action, hybrid"):
        SearchAdversary("both", 5, 1)
    with pytest.raises(ValueError, match="valid targets: obs, action, hybrid"):
        search_attack(None, None, None, 0.1, 0.1, "both", jax.random.PRNGKey(0), TINY)
    with pytest.raises(ValueError, match="out of range"):
        search_attack(None, None, None, 1.5, 0.1, "hybrid", jax.random.PRNGKey(0), TINY)
    with pytest.raises(ValueError, match="valid methods"):
        SearchConfig(method="pso")
    assert SearchConfig().episodes == 6400  # the default budget: that of the black-box attack it answers


def test_a_zero_budget_part_is_not_searched_and_its_rows_stay_zero():
    adv = SearchAdversary("hybrid", 3, 2)
    d_s = 3
    mask = lambda eta, kappa: np.asarray(search._mask(adv, eta, kappa))  # noqa: E731
    w_rows = lambda m: m[: 5 * d_s].reshape(5, d_s)  # noqa: E731
    m = mask(0.1, 0.0)  # no observation budget: only the action rows are searched
    assert np.all(w_rows(m)[:d_s] == 0) and np.all(w_rows(m)[d_s:] == 1)
    assert np.all(m[5 * d_s:] == [0, 0, 0, 1, 1])
    m = mask(0.0, 0.1)
    assert np.all(w_rows(m)[:d_s] == 1) and np.all(w_rows(m)[d_s:] == 0)
    assert np.all(mask(0.0, 0.0) == 0)
    assert np.all(np.asarray(search._mask(SearchAdversary("obs", 3, 2), 0.1, 0.1))[5 * d_s:] == [1, 1, 1, 0, 0])
    # The adversary zeroes the untargeted part whatever its params hold.
    params = {"W": jnp.ones((5, d_s)), "b": jnp.ones(5)}
    a_s, a_a = SearchAdversary("action", 3, 2).mode(params, jnp.ones((4, d_s)))
    assert a_s.shape == (4, 3) and a_a.shape == (4, 2)
    assert np.all(np.asarray(a_s) == 0) and np.all(np.asarray(a_a) > 0.9)
    a_s, a_a, raw, logp = SearchAdversary("obs", 3, 2).sample(params, jnp.ones((4, d_s)), None)
    assert np.all(np.asarray(a_a) == 0) and raw is None and logp.shape == (4,)


def test_params_round_trip_through_a_flat_dict_of_arrays():
    stats = init_stats(3)
    state = PlayerState({"W": jnp.arange(15.0).reshape(5, 3), "b": jnp.arange(5.0)}, None, stats)
    arrays = search.to_arrays(state)
    assert all(isinstance(v, jax.Array) for v in arrays.values())
    back = search.from_arrays({k: np.asarray(v) for k, v in arrays.items()})
    for x, y in zip(jax.tree_util.tree_leaves(state), jax.tree_util.tree_leaves(back)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_policy_with_hidden_layers_unflattens_and_stays_in_the_box():
    adv, hidden = SearchAdversary("hybrid", 3, 2), (4,)
    dim = (4 * 3 + 4) + (5 * 4 + 5)
    mask = np.asarray(search._mask(adv, 0.0, 0.1, hidden))
    assert mask.shape == (dim,) and np.all(mask[:16] == 1)  # the hidden layer is searched where any part is on
    assert np.all(np.asarray(search._mask(adv, 0.0, 0.0, hidden)) == 0)
    params = search._unflatten(adv, 10.0 * jax.random.normal(jax.random.PRNGKey(0), (dim,)), 1.0, hidden)
    assert {k: v.shape for k, v in params.items()} == {"hidden0_W": (4, 3), "hidden0_b": (4,), "W": (5, 4), "b": (5,)}
    a_s, a_a = adv.mode(params, jax.random.normal(jax.random.PRNGKey(1), (7, 3)))
    assert a_s.shape == (7, 3) and a_a.shape == (7, 2)
    assert np.abs(np.asarray(a_s)).max() <= 1.0 and np.abs(np.asarray(a_a)).max() <= 1.0
    assert np.asarray(search._init_std(adv, hidden, 1.0)).shape == (dim,)
