"""Numerical tests of the RL building blocks against independent references.

Every check compares asabench's JAX code with plain numpy / Python loops written here, or with
hand computation. No environment is simulated and nothing is trained: tiny arrays, tiny
networks (hidden (8, 8)), CPU only.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from asabench import ppo
from asabench.envs import select
from asabench.networks import (
    MIN_STD,
    Adversary,
    Protagonist,
    TwoHeadPolicy,
    gaussian_entropy,
    tanh_gaussian_entropy,
    gaussian_log_prob,
    gaussian_mode,
    gaussian_sample,
)
from asabench.normalizer import RunningStats, init_stats, normalize, std, update_stats
from asabench.perturbation import action_bounds, observation_bounds, perturb_action, perturb_observation
from asabench.ppo import PlayerState
from asabench.rollout import Game

OBS, ACT, HID = 3, 2, (8, 8)
REF_MIN_STD = 1e-3
"""brax's min_std (ppo networks' NormalTanhDistribution): the references use their own copy, so a
changed floor in the implementation fails test_min_std_is_brax_s."""


def np_(x):
    return np.asarray(x, dtype=np.float64)


# ------------------------------------------------------------------ numpy references (independent)
def ref_softplus(x):
    x = np_(x)
    return np.log1p(np.exp(-np.abs(x))) + np.maximum(x, 0.0)


def ref_loc_scale(logits):
    logits = np_(logits)
    d = logits.shape[-1] // 2
    return logits[..., :d], ref_softplus(logits[..., d:]) + REF_MIN_STD


def ref_normal_log_prob(logits, raw):
    """Diagonal Normal log-density, written out from the textbook formula."""
    mu, sigma = ref_loc_scale(logits)
    raw = np_(raw)
    d = mu.shape[-1]
    quad = np.sum(((raw - mu) / sigma) ** 2, axis=-1)
    return -0.5 * quad - np.sum(np.log(sigma), axis=-1) - 0.5 * d * np.log(2.0 * np.pi)


def ref_normal_entropy(logits):
    _, sigma = ref_loc_scale(logits)
    d = sigma.shape[-1]
    # H = d/2 * log(2 pi e) + sum log sigma
    return 0.5 * d * np.log(2.0 * np.pi * np.e) + np.sum(np.log(sigma), axis=-1)


def ref_tanh_entropy(logits, noise):
    """H(tanh U) = H(U) + E log(1 - tanh(U)^2), the expectation at one sample u = mu + sigma * noise."""
    mu, sigma = ref_loc_scale(logits)
    u = mu + sigma * np_(noise).astype(np.float64)
    return ref_normal_entropy(logits) + np.sum(np.log1p(-np.tanh(u) ** 2), axis=-1)


def ref_dense(p, x):
    return np_(x) @ np_(p["kernel"]) + np_(p["bias"])


def ref_mlp(p, x, n_layers, activate_final=False):
    for i in range(n_layers):
        x = ref_dense(p[f"Dense_{i}"], x)
        if i < n_layers - 1 or activate_final:
            x = np.tanh(x)
    return x


def ref_two_head(params, obs, a_s):
    """Independent forward pass of TwoHeadPolicy from its parameter tree."""
    p = params["policy"]["params"]
    f = ref_mlp(p["trunk"], obs, len(HID), activate_final=True)
    logits_s = ref_dense(p["head_s"], f)
    logits_a = ref_dense(p["head_a"], np.concatenate([f, np_(a_s)], axis=-1))
    return f, logits_s, logits_a


def randomize_biases(params, seed, scale=0.3):
    """Initial biases are zero; make them nonzero (in numpy) so the tests are not degenerate."""
    rng = np.random.default_rng(seed)

    def f(path, leaf):
        if getattr(path[-1], "key", None) == "bias":
            leaf = jnp.asarray(np.asarray(leaf) + scale * rng.normal(size=leaf.shape), leaf.dtype)
        return leaf

    return jax.tree_util.tree_map_with_path(f, params)


# --------------------------------------------------------------------------------------- 1. GAE
def ref_gae(rewards, values, next_values, terminations, truncations, gamma, lam):
    """Plain Python double loop over a time-major [T, B] batch."""
    T, B = rewards.shape
    adv = np.zeros((T, B))
    for b in range(B):
        running = 0.0
        for t in reversed(range(T)):
            term = bool(terminations[t, b])
            done = term or bool(truncations[t, b])
            bootstrap = 0.0 if term else gamma * next_values[t, b]
            delta = rewards[t, b] + bootstrap - values[t, b]
            running = delta + (0.0 if done else gamma * lam * running)
            adv[t, b] = running
    return adv, adv + values


def _gae_inputs(seed=0, T=9, B=6):
    rng = np.random.default_rng(seed)
    rewards = rng.normal(size=(T, B))
    values = rng.normal(size=(T, B))
    next_values = rng.normal(size=(T, B))
    term = (rng.random((T, B)) < 0.2).astype(np.float64)
    trunc = ((rng.random((T, B)) < 0.2) & (term == 0)).astype(np.float64)
    # make sure both kinds occur, including in the same column
    term[2, 0], trunc[2, 0] = 1.0, 0.0
    trunc[5, 0], term[5, 0] = 1.0, 0.0
    trunc[3, 1], term[3, 1] = 1.0, 0.0
    return rewards, values, next_values, term, trunc


def _run_gae(rewards, values, next_values, term, dones, gamma, lam):
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    adv, tgt = ppo.compute_gae(f(rewards), f(values), f(next_values), f(term), f(dones), gamma, lam)
    return np_(adv), np_(tgt)


@pytest.mark.parametrize("gamma,lam", [(0.99, 0.95), (0.9, 0.5), (0.97, 1.0), (0.8, 0.0)])
def test_gae_matches_python_loop(gamma, lam):
    rewards, values, next_values, term, trunc = _gae_inputs()
    assert term.sum() > 0 and trunc.sum() > 0
    dones = np.maximum(term, trunc)
    adv, tgt = _run_gae(rewards, values, next_values, term, dones, gamma, lam)
    ref_adv, ref_tgt = ref_gae(rewards, values, next_values, term, trunc, gamma, lam)
    np.testing.assert_allclose(adv, ref_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(tgt, ref_tgt, rtol=1e-5, atol=1e-5)


def test_gae_hand_example_three_steps():
    gamma, lam = 0.9, 0.5
    r = np.array([[1.0], [2.0], [3.0]])
    v = np.array([[0.5], [1.0], [1.5]])
    nv = np.array([[1.0], [4.0], [2.0]])
    # step 0: nothing; step 1: time limit (bootstrap kept, recursion cut); step 2: termination
    term = np.array([[0.0], [0.0], [1.0]])
    trunc = np.array([[0.0], [1.0], [0.0]])
    adv, tgt = _run_gae(r, v, nv, term, np.maximum(term, trunc), gamma, lam)
    # d0 = 1 + .9*1 - .5 = 1.4 ; d1 = 2 + .9*4 - 1 = 4.6 ; d2 = 3 - 1.5 = 1.5
    # A2 = 1.5 ; A1 = 4.6 (cut) ; A0 = 1.4 + .45*4.6 = 3.47
    np.testing.assert_allclose(adv[:, 0], [3.47, 4.6, 1.5], atol=1e-5)
    np.testing.assert_allclose(tgt[:, 0], [3.97, 5.6, 3.0], atol=1e-5)

    # the same rewards with no episode end at all
    zeros = np.zeros_like(term)
    adv, _ = _run_gae(r, v, nv, zeros, zeros, gamma, lam)
    # A2 = 3 + 1.8 - 1.5 = 3.3 ; A1 = 4.6 + .45*3.3 = 6.085 ; A0 = 1.4 + .45*6.085 = 4.13825
    np.testing.assert_allclose(adv[:, 0], [4.13825, 6.085, 3.3], atol=1e-5)

    # truncation wrongly treated as termination: d1 = 2 - 1 = 1 -> A = [1.85, 1, 1.5]
    done = np.maximum(term, trunc)
    adv_bad, _ = _run_gae(r, v, nv, done, done, gamma, lam)
    np.testing.assert_allclose(adv_bad[:, 0], [1.85, 1.0, 1.5], atol=1e-5)


def test_gae_truncation_is_not_termination():
    rewards, values, next_values, term, trunc = _gae_inputs(seed=1)
    dones = np.maximum(term, trunc)
    ref_adv, _ = ref_gae(rewards, values, next_values, term, trunc, 0.99, 0.95)
    adv, _ = _run_gae(rewards, values, next_values, term, dones, 0.99, 0.95)
    np.testing.assert_allclose(adv, ref_adv, rtol=1e-5, atol=1e-5)
    # bug 1: drop the bootstrap at a time limit
    adv_as_term, _ = _run_gae(rewards, values, next_values, dones, dones, 0.99, 0.95)
    assert np.max(np.abs(adv_as_term - ref_adv)) > 1e-2
    # bug 2: do not cut the recursion at a time limit
    adv_no_cut, _ = _run_gae(rewards, values, next_values, term, term, 0.99, 0.95)
    assert np.max(np.abs(adv_no_cut - ref_adv)) > 1e-2
    # a column with no flag at all: both mistakes leave it alone, so they differ only where flags are
    term[:, -1] = trunc[:, -1] = 0.0
    dones = np.maximum(term, trunc)
    ref_adv, _ = ref_gae(rewards, values, next_values, term, trunc, 0.99, 0.95)
    adv_as_term, _ = _run_gae(rewards, values, next_values, dones, dones, 0.99, 0.95)
    np.testing.assert_allclose(adv_as_term[:, -1], ref_adv[:, -1], rtol=1e-5, atol=1e-5)
    assert np.max(np.abs(adv_as_term[:, :-1] - ref_adv[:, :-1])) > 1e-2


def test_trainer_feeds_gae_the_true_final_state_and_the_sign_of_each_player():
    """Trainer._advantages on a hand-built trajectory, with V(o) = o . w as the value function.

    Steps (one env): 0 plain, 1 time limit (the next seen observation is a reset one), 2 plain,
    3 termination. The protagonist bootstraps from the next observation it sees, or from the true
    final state at an episode end; the adversary, which sees true states, from the final state at
    every step, and plays for -r."""
    from asabench import trainer
    from conftest import tiny_config

    cfg = tiny_config(method="asa", eta=0.05, kappa=0.05, normalize_observations=False, reward_scaling=2.0)
    tr = trainer.make_train(cfg)
    rng = np.random.default_rng(3)
    w = np.array([0.7, -1.3, 0.4])
    V = lambda o: np.asarray(o) @ w  # noqa: E731
    obs = rng.normal(size=(4, 1, 3)).astype(np.float32)        # what the player saw at each step
    final_obs = rng.normal(size=(4, 1, 3)).astype(np.float32)  # the true state each step reached
    boot_obs = rng.normal(size=(1, 3)).astype(np.float32)      # what it sees after the last step
    reward = rng.normal(size=(4, 1)).astype(np.float32)
    done = np.array([[0.0], [1.0], [0.0], [1.0]], np.float32)
    term = np.array([[0.0], [0.0], [0.0], [1.0]], np.float32)
    traj = {"reward": jnp.asarray(reward), "done": jnp.asarray(done), "termination": jnp.asarray(term)}
    player = type("P", (), {"params": jnp.asarray(w, jnp.float32), "stats": None})()
    value_fn = lambda params, o: o @ params  # noqa: E731
    trunc = done * (1 - term)

    adv, targets = tr._advantages(player, value_fn, jnp.asarray(obs), jnp.asarray(final_obs), jnp.asarray(boot_obs),
                                  traj, 1.0)
    seen_next = np.concatenate([obs[1:], boot_obs[None]], 0)
    next_v = np.where(done > 0, V(final_obs), V(seen_next))
    ref_adv, ref_t = ref_gae(2.0 * reward, V(obs), next_v, term, trunc, cfg.discounting, cfg.gae_lambda)
    np.testing.assert_allclose(np.asarray(adv), ref_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(targets), ref_t, rtol=1e-5, atol=1e-5)
    # bootstrapping the time limit from the reset observation would be a different answer
    wrong, _ = ref_gae(2.0 * reward, V(obs), V(seen_next), term, trunc, cfg.discounting, cfg.gae_lambda)
    assert abs(wrong[1, 0] - ref_adv[1, 0]) > 1e-2

    adv_a, _ = tr._advantages(player, value_fn, jnp.asarray(obs), jnp.asarray(final_obs), None, traj, -1.0)
    ref_a, _ = ref_gae(-2.0 * reward, V(obs), V(final_obs), term, trunc, cfg.discounting, cfg.gae_lambda)
    np.testing.assert_allclose(np.asarray(adv_a), ref_a, rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------ 2. clipped surrogate
def test_clipped_surrogate_hand_cases():
    eps = 0.2
    ratios = np.array([1.1, 1.5, 0.5, 0.9, 1.5, 0.5, 1.0, 0.8, 1.2])
    advs = np.array([2.0, 2.0, 2.0, -1.0, -1.0, -1.0, 3.0, 1.0, -2.0])
    # min(r A, clip(r) A), case by case:
    # r=1.1,A=2  inside          -> 2.2
    # r=1.5,A=2  above, A>0      -> min(3.0, 2.4) = 2.4  (clipped)
    # r=0.5,A=2  below, A>0      -> min(1.0, 1.6) = 1.0  (unclipped)
    # r=0.9,A=-1 inside          -> -0.9
    # r=1.5,A=-1 above, A<0      -> min(-1.5, -1.2) = -1.5 (unclipped)
    # r=0.5,A=-1 below, A<0      -> min(-0.5, -0.8) = -0.8 (clipped)
    # r=1.0,A=3                  -> 3.0
    # r=0.8,A=1  on the boundary -> 0.8
    # r=1.2,A=-2 on the boundary -> -2.4
    per = np.array([2.2, 2.4, 1.0, -0.9, -1.5, -0.8, 3.0, 0.8, -2.4])
    old = np.array([0.3, -1.0, 0.7, 0.0, 2.0, -0.5, 1.1, -2.0, 0.4])
    new = old + np.log(ratios)
    out = ppo.clipped_surrogate(jnp.asarray(new, jnp.float32), jnp.asarray(old, jnp.float32),
                                jnp.asarray(advs, jnp.float32), eps)
    assert float(out) == pytest.approx(-per.mean(), abs=1e-5)
    # each case on its own
    for i in range(len(per)):
        o = ppo.clipped_surrogate(jnp.float32(new[i])[None], jnp.float32(old[i])[None],
                                  jnp.float32(advs[i])[None], eps)
        assert float(o) == pytest.approx(-per[i], abs=1e-5), i


def test_clipped_surrogate_random_vs_numpy():
    rng = np.random.default_rng(3)
    lp, olp, adv = rng.normal(size=64) * 0.5, rng.normal(size=64) * 0.5, rng.normal(size=64)
    eps = 0.15
    r = np.exp(lp - olp)
    ref = -np.mean(np.minimum(r * adv, np.clip(r, 1 - eps, 1 + eps) * adv))
    out = ppo.clipped_surrogate(jnp.asarray(lp, jnp.float32), jnp.asarray(olp, jnp.float32),
                                jnp.asarray(adv, jnp.float32), eps)
    assert float(out) == pytest.approx(ref, rel=1e-5, abs=1e-6)


# ------------------------------------------------------------------------------- 3. ppo_loss
def _stub_batch(n=16, seed=4):
    rng = np.random.default_rng(seed)
    return {k: jnp.asarray(v, jnp.float32) for k, v in {
        "obs": rng.normal(size=(n, 3)),
        "raw": rng.normal(size=(n, 2)),
        "log_prob": rng.normal(size=n) * 0.3,
        "advantages": rng.normal(size=n) * 2.0 + 1.0,
        "targets": rng.normal(size=n),
        "noise": rng.normal(size=(n, 2)),
    }.items()}


def _stub_lpe(params, obs, raw, noise):
    lp = params["a"] * raw[:, 0] + 0.1 * obs[:, 1]
    ent = params["b"] + obs[:, 0] ** 2 + noise[:, 1]
    return lp, ent


def _stub_value(params, obs):
    return params["c"] * obs[:, 2]


@pytest.mark.parametrize("normalize_advantage", [False, True])
def test_ppo_loss_composition(normalize_advantage):
    batch = _stub_batch()
    params = {"a": jnp.float32(0.4), "b": jnp.float32(1.3), "c": jnp.float32(-0.7)}
    eps, vf_cost, ent_cost = 0.2, 0.5, 0.01
    total, m = ppo.ppo_loss(params, batch, log_prob_entropy=_stub_lpe, value=_stub_value,
                            clipping_epsilon=eps, vf_cost=vf_cost, entropy_cost=ent_cost,
                            normalize_advantage=normalize_advantage)
    b = {k: np_(v) for k, v in batch.items()}
    lp = 0.4 * b["raw"][:, 0] + 0.1 * b["obs"][:, 1]
    ent = 1.3 + b["obs"][:, 0] ** 2 + b["noise"][:, 1]  # the loss hands the batch's noise on
    v = -0.7 * b["obs"][:, 2]
    adv = b["advantages"]
    if normalize_advantage:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    r = np.exp(lp - b["log_prob"])
    pol = -np.mean(np.minimum(r * adv, np.clip(r, 1 - eps, 1 + eps) * adv))
    vl = np.mean((v - b["targets"]) ** 2)
    ref_total = pol + vf_cost * vl - ent_cost * ent.mean()
    assert float(m["policy_loss"]) == pytest.approx(pol, rel=1e-5, abs=1e-6)
    assert float(m["value_loss"]) == pytest.approx(vl, rel=1e-5)
    assert float(m["entropy"]) == pytest.approx(ent.mean(), rel=1e-5)
    assert float(m["approx_kl"]) == pytest.approx(np.mean(b["log_prob"] - lp), rel=1e-4, abs=1e-6)
    assert float(total) == pytest.approx(ref_total, rel=1e-5, abs=1e-6)
    assert float(m["total_loss"]) == pytest.approx(ref_total, rel=1e-5, abs=1e-6)


def test_ppo_loss_normalisation_changes_policy_loss_only():
    batch = _stub_batch(seed=5)
    params = {"a": jnp.float32(0.4), "b": jnp.float32(1.3), "c": jnp.float32(-0.7)}
    kw = dict(log_prob_entropy=_stub_lpe, value=_stub_value, clipping_epsilon=0.2, vf_cost=0.5,
              entropy_cost=0.01)
    t0, m0 = ppo.ppo_loss(params, batch, normalize_advantage=False, **kw)
    t1, m1 = ppo.ppo_loss(params, batch, normalize_advantage=True, **kw)
    assert abs(float(m0["policy_loss"]) - float(m1["policy_loss"])) > 1e-3
    assert float(m0["value_loss"]) == float(m1["value_loss"])
    assert float(m0["entropy"]) == float(m1["entropy"])
    # normalisation is invariant to an affine change of the advantages (positive scale)
    b2 = dict(batch, advantages=3.0 * batch["advantages"] + 5.0)
    _, m2 = ppo.ppo_loss(params, b2, normalize_advantage=True, **kw)
    assert float(m2["policy_loss"]) == pytest.approx(float(m1["policy_loss"]), abs=1e-5)


def test_update_uses_every_trajectory_once_per_epoch():
    """Linear loss + SGD(lr=1): after E epochs of M minibatches, w = w0 - E * M * mean(x),
    whatever the permutation, iff every trajectory lands in exactly one minibatch per epoch and
    the leaves stay aligned under the shuffle."""
    N, T, D, M, E = 8, 3, 2, 4, 3
    rng = np.random.default_rng(6)
    x = rng.normal(size=(N, T, D)).astype(np.float32)
    idx = np.broadcast_to(np.arange(N, dtype=np.float32)[:, None], (N, T)).copy()
    x[..., 0] += 10.0 * idx  # the first feature encodes the trajectory index
    data = {"x": jnp.asarray(x), "idx": jnp.asarray(idx)}
    shapes = []

    def loss_fn(params, flat):
        shapes.append((flat["x"].shape, flat["idx"].shape))
        xm = flat["x"].mean(0)
        mismatch = jnp.sum(jnp.abs(jnp.round((flat["x"][:, 0]) / 10.0) - flat["idx"]))
        return jnp.sum(params["w"] * xm), {"mismatch": mismatch, "rows": flat["x"][:, 1].sum()}

    w0 = jnp.asarray([0.5, -1.0], jnp.float32)
    opt = optax.sgd(1.0)
    player = PlayerState(params={"w": w0}, opt_state=opt.init({"w": w0}), stats=init_stats(D))
    new, metrics = ppo.update(player, data, jax.random.PRNGKey(0), optimizer=opt, loss_fn=loss_fn,
                              num_epochs=E, num_minibatches=M)
    assert shapes and all(s == ((N // M * T, D), (N // M * T,)) for s in shapes)
    expected = np_(w0) - E * M * x.reshape(-1, D).astype(np.float64).mean(0)
    np.testing.assert_allclose(np_(new.params["w"]), expected, rtol=1e-4, atol=1e-4)
    assert float(metrics["mismatch"]) == 0.0
    # mean over minibatches of per-minibatch sums = total sum / M
    assert float(metrics["rows"]) == pytest.approx(x[..., 1].sum() / M, rel=1e-4, abs=1e-4)
    assert "grad_norm" in metrics


def test_update_shuffles_trajectories_afresh_every_epoch():
    """The minibatches are random groups of whole trajectories, drawn again each epoch: an update
    that cut the batch into the same contiguous blocks every time passes the test above."""
    N, T, M, E = 8, 3, 4, 3
    idx = jnp.asarray(np.broadcast_to(np.arange(N, dtype=np.float32)[:, None], (N, T)).copy())
    seen = []

    def loss_fn(params, flat):
        jax.debug.callback(lambda i: seen.append(tuple(sorted({int(v) for v in np.asarray(i)}))), flat["idx"],
                           ordered=True)
        return jnp.mean(flat["idx"]) * params["w"][0], {}

    w0 = jnp.zeros(1, jnp.float32)
    opt = optax.sgd(1.0)
    player = PlayerState(params={"w": w0}, opt_state=opt.init({"w": w0}), stats=init_stats(1))
    ppo.update(player, {"idx": idx}, jax.random.PRNGKey(0), optimizer=opt, loss_fn=loss_fn,
               num_epochs=E, num_minibatches=M)
    jax.effects_barrier()
    assert len(seen) == E * M
    epochs = [seen[e * M:(e + 1) * M] for e in range(E)]
    for groups in epochs:  # each epoch: M groups of N/M whole trajectories, together all of them
        assert all(len(g) == N // M for g in groups) and sorted(sum(groups, ())) == list(range(N))
    blocks = [tuple(range(i, i + N // M)) for i in range(0, N, N // M)]
    assert all(groups != blocks for groups in epochs), epochs
    assert len({tuple(groups) for groups in epochs}) == E, epochs


# -------------------------------------------------------------------------- 4. perturbation
def test_perturbation_formulas_vs_numpy():
    rng = np.random.default_rng(7)
    s = rng.normal(size=(50, OBS)) * 3.0
    a = np.tanh(rng.normal(size=(50, ACT)) * 2.0)
    ab_s = rng.uniform(-2.0, 2.0, size=(50, OBS))  # partly outside [-1, 1]
    ab_a = rng.uniform(-2.0, 2.0, size=(50, ACT))
    kappa, eta = 0.3, 0.4
    f = lambda z: jnp.asarray(z, jnp.float32)  # noqa: E731
    out_s = np_(perturb_observation(f(s), f(ab_s), kappa))
    out_a = np_(perturb_action(f(a), f(ab_a), eta))
    ref_s = s * (1.0 + kappa * np.clip(ab_s, -1, 1))
    ref_a = np.clip(a + eta * np.clip(ab_a, -1, 1), -1, 1)
    np.testing.assert_allclose(out_s, ref_s, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out_a, ref_a, rtol=1e-5, atol=1e-5)


def test_perturbation_clips_a_bar():
    s = jnp.asarray([2.0, -4.0, 1.0])
    # a_bar = +-5 acts like +-1
    np.testing.assert_allclose(np_(perturb_observation(s, jnp.asarray([5.0, -5.0, 1.0]), 0.5)),
                               [3.0, -2.0, 1.5], atol=1e-6)
    np.testing.assert_allclose(np_(perturb_observation(s, jnp.asarray([1.0, -1.0, 1.0]), 0.5)),
                               [3.0, -2.0, 1.5], atol=1e-6)
    a = jnp.asarray([0.0, 0.5])
    np.testing.assert_allclose(np_(perturb_action(a, jnp.asarray([-7.0, 3.0]), 0.2)), [-0.2, 0.7],
                               atol=1e-6)
    # the final clip to the action box
    np.testing.assert_allclose(np_(perturb_action(jnp.asarray([0.9, -0.95]), jnp.asarray([1.0, -1.0]), 0.3)),
                               [1.0, -1.0], atol=0)


def test_zero_budget_identities():
    rng = np.random.default_rng(8)
    s = jnp.asarray(rng.normal(size=(40, OBS)) * 5.0, jnp.float32)
    ab = jnp.asarray(rng.uniform(-3, 3, size=(40, OBS)), jnp.float32)
    out = perturb_observation(s, ab, 0.0)
    assert out.dtype == s.dtype
    assert np.asarray(out).tobytes() == np.asarray(s).tobytes()  # bitwise
    a = jnp.asarray(np.concatenate([rng.uniform(-1, 1, size=(38, ACT)),
                                    [[-1.0, 1.0], [1.0, -1.0]]]), jnp.float32)
    aba = jnp.asarray(rng.uniform(-3, 3, size=(40, ACT)), jnp.float32)
    np.testing.assert_array_equal(np.asarray(perturb_action(a, aba, 0.0)), np.asarray(a))


def test_bounds_contain_every_perturbation():
    rng = np.random.default_rng(9)
    f = lambda z: jnp.asarray(z, jnp.float32)  # noqa: E731
    s = f(rng.normal(size=(1, 7)) * 4.0)
    a = f(np.tanh(rng.normal(size=(1, 5)) * 2.0).tolist())
    kappa, eta = 0.25, 0.35
    ab_s = rng.uniform(-1.5, 1.5, size=(2000, 7))
    ab_s[:2] = [[1.0] * 7, [-1.0] * 7]  # the extremes
    ab_a = rng.uniform(-1.5, 1.5, size=(2000, 5))
    ab_a[:2] = [[1.0] * 5, [-1.0] * 5]
    ps = np.asarray(perturb_observation(s, f(ab_s), kappa))
    pa = np.asarray(perturb_action(a, f(ab_a), eta))
    lo_s, hi_s = map(np.asarray, observation_bounds(s, kappa))
    lo_a, hi_a = map(np.asarray, action_bounds(a, eta))
    assert np.all(ps >= lo_s) and np.all(ps <= hi_s)
    assert np.all(pa >= lo_a) and np.all(pa <= hi_a)
    # the bounds are tight: the extremes reach them
    np.testing.assert_allclose(ps[:2].min(0), lo_s[0], rtol=1e-6)
    np.testing.assert_allclose(ps[:2].max(0), hi_s[0], rtol=1e-6)
    np.testing.assert_allclose(pa[:2].min(0), lo_a[0], atol=1e-6)
    np.testing.assert_allclose(pa[:2].max(0), hi_a[0], atol=1e-6)
    # and the numpy form of the sets
    sn, an = np_(s)[0], np_(a)[0]
    np.testing.assert_allclose(lo_s[0], np.minimum(sn * (1 - kappa), sn * (1 + kappa)), rtol=1e-6)
    np.testing.assert_allclose(hi_s[0], np.maximum(sn * (1 - kappa), sn * (1 + kappa)), rtol=1e-6)
    np.testing.assert_allclose(lo_a[0], np.clip(an - eta, -1, 1), atol=1e-6)
    np.testing.assert_allclose(hi_a[0], np.clip(an + eta, -1, 1), atol=1e-6)


# ------------------------------------------------------------------------ 5. tanh-Gaussian
def test_min_std_is_brax_s():
    assert MIN_STD == REF_MIN_STD


def test_gaussian_log_prob_vs_numpy():
    rng = np.random.default_rng(10)
    logits = rng.normal(size=(30, 8)) * 2.0  # d = 4, including very small and large scales
    raw = rng.normal(size=(30, 4)) * 2.0
    out = np_(gaussian_log_prob(jnp.asarray(logits, jnp.float32), jnp.asarray(raw, jnp.float32)))
    ref = ref_normal_log_prob(logits, raw)
    np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-4)
    # a single point by hand: mu=0.5, s=0 -> sigma = log 2 + 1e-3, raw = 1
    sig = math.log(2.0) + REF_MIN_STD
    hand = -0.5 * (0.5 / sig) ** 2 - math.log(sig) - 0.5 * math.log(2 * math.pi)
    got = float(gaussian_log_prob(jnp.asarray([0.5, 0.0]), jnp.asarray([1.0])))
    assert got == pytest.approx(hand, rel=1e-5)
    np.testing.assert_array_equal(np.asarray(gaussian_mode(jnp.asarray(logits))), np.asarray(jnp.asarray(logits))[:, :4])


def test_gaussian_entropy_analytic_and_monte_carlo():
    rng = np.random.default_rng(11)
    logits = rng.normal(size=(5, 6)) * 1.5
    out = np_(gaussian_entropy(jnp.asarray(logits, jnp.float32)))
    np.testing.assert_allclose(out, ref_normal_entropy(logits), rtol=1e-5, atol=1e-5)

    one = jnp.asarray(logits[2], jnp.float32)
    n = 200_000
    samples = gaussian_sample(jnp.broadcast_to(one, (n, 6)), jax.random.PRNGKey(1))
    # sample statistics agree with (loc, scale)
    mu, sigma = ref_loc_scale(logits[2])
    np.testing.assert_allclose(np_(samples).mean(0), mu, atol=0.02 * sigma.max() + 1e-3)
    np.testing.assert_allclose(np_(samples).std(0), sigma, rtol=0.02)
    mc = -float(jnp.mean(gaussian_log_prob(jnp.broadcast_to(one, (n, 6)), samples)))
    assert mc == pytest.approx(out[2], abs=0.02)
    # the MC estimate is also consistent with the numpy density
    mc_np = -ref_normal_log_prob(np.broadcast_to(logits[2], (n, 6)), np_(samples)).mean()
    assert mc_np == pytest.approx(ref_normal_entropy(logits[2]), abs=0.02)


def test_tanh_gaussian_entropy_is_the_entropy_of_the_squashed_action():
    """Averaged over noise, the estimator is H(tanh U) = -E log p_Y(tanh U), here integrated
    numerically with p_Y(tanh u) = p_U(u) cosh(u)^2 (the change of variables y = tanh u); unlike the
    Gaussian's entropy it is bounded by that of U(-1, 1), log 2."""
    for loc, s in ((0.3, -0.5), (0.0, 1.0), (1.5, 0.2), (0.0, 4.0)):
        logits = jnp.asarray([[loc, s]], jnp.float32)
        mu, sigma = (float(v[0, 0]) for v in ref_loc_scale(np.array([[loc, s]])))
        u = np.linspace(mu - 12 * sigma, mu + 12 * sigma, 2_000_001)
        log_p_u = -0.5 * ((u - mu) / sigma) ** 2 - np.log(sigma * np.sqrt(2 * np.pi))
        log_cosh = np.logaddexp(u, -u) - np.log(2.0)
        integrand = -np.exp(log_p_u) * (log_p_u + 2.0 * log_cosh)
        exact = float(np.sum((integrand[1:] + integrand[:-1]) / 2 * np.diff(u)))
        noise = jax.random.normal(jax.random.PRNGKey(7), (400_000, 1))
        est = np_(tanh_gaussian_entropy(jnp.broadcast_to(logits, (400_000, 2)), noise))
        mc = float(est.mean())
        assert mc == pytest.approx(exact, abs=5 * est.std() / np.sqrt(est.size) + 1e-3), (loc, s)
        assert mc <= math.log(2.0) + 0.01
    # the Gaussian's own entropy keeps growing with the scale; the squashed one does not
    wide = jnp.asarray([[0.0, 8.0]], jnp.float32)
    noise = jax.random.normal(jax.random.PRNGKey(8), (100_000, 1))
    assert float(gaussian_entropy(wide)[0]) > 3.0
    assert float(jnp.mean(tanh_gaussian_entropy(jnp.broadcast_to(wide, (100_000, 2)), noise))) < 0.0


def test_protagonist_vs_numpy_forward():
    prot = Protagonist(OBS, ACT, HID, HID)
    params = randomize_biases(prot.init(jax.random.PRNGKey(2)), 3)
    obs = jnp.asarray(np.random.default_rng(12).normal(size=(6, OBS)), jnp.float32)
    logits = ref_mlp(params["policy"]["params"], obs, len(HID) + 1)
    action, raw, logp = prot.sample(params, obs, jax.random.PRNGKey(4))
    np.testing.assert_allclose(np_(action), np.tanh(np_(raw)), atol=1e-6)
    np.testing.assert_allclose(np_(logp), ref_normal_log_prob(logits, raw), rtol=1e-4, atol=1e-4)
    noise = jnp.asarray(np.random.default_rng(19).normal(size=(6, ACT)), jnp.float32)
    lp, ent = prot.log_prob_entropy(params, obs, raw, noise)
    np.testing.assert_allclose(np_(lp), np_(logp), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np_(ent), ref_tanh_entropy(logits, noise), rtol=1e-4, atol=1e-4)
    _, ent_gaussian = prot.log_prob_entropy(params, obs, raw)  # entropy_estimator = "gaussian"
    np.testing.assert_allclose(np_(ent_gaussian), ref_normal_entropy(logits), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np_(prot.mode(params, obs)), np.tanh(logits[:, :ACT]), atol=1e-5)
    v = ref_mlp(params["value"]["params"], obs, len(HID) + 1)[:, 0]
    np.testing.assert_allclose(np_(prot.value(params, obs)), v, rtol=1e-5, atol=1e-5)


# --------------------------------------------------------------------- 6. two-head adversary
@pytest.fixture(scope="module")
def two_head():
    adv = Adversary("two_head", OBS, ACT, HID, HID)
    params = randomize_biases(adv.init(jax.random.PRNGKey(20)), 21)
    obs = jnp.asarray(np.random.default_rng(13).normal(size=(6, OBS)), jnp.float32)
    return adv, params, obs


def test_two_head_module_matches_numpy(two_head):
    adv, params, obs = two_head
    a_s = jnp.tanh(jnp.asarray(np.random.default_rng(14).normal(size=(6, OBS)), jnp.float32))
    f, logits_s = adv._two.apply(params["policy"], obs, method=TwoHeadPolicy.state_head)
    logits_a = adv._two.apply(params["policy"], f, a_s, method=TwoHeadPolicy.action_head)
    rf, rls, rla = ref_two_head(params, obs, a_s)
    np.testing.assert_allclose(np_(f), rf, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np_(logits_s), rls, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np_(logits_a), rla, rtol=1e-5, atol=1e-5)


def test_two_head_action_head_depends_on_state_perturbation(two_head):
    adv, params, obs = two_head
    rng = np.random.default_rng(15)
    raw_s1 = jnp.asarray(rng.normal(size=(6, OBS)), jnp.float32)
    raw_s2 = raw_s1 + 0.7
    raw_a = jnp.asarray(rng.normal(size=(6, ACT)), jnp.float32)
    # the heads from the independent numpy forward pass, not from the module under test
    _, logits_s, la1 = ref_two_head(params, np_(obs), np.tanh(np_(raw_s1)))
    _, _, la2 = ref_two_head(params, np_(obs), np.tanh(np_(raw_s2)))
    assert np.all(np.abs(np_(la1) - np_(la2)).max(-1) > 1e-3)
    # the action part of the log-prob changes ...
    lpa1, lpa2 = ref_normal_log_prob(la1, raw_a), ref_normal_log_prob(la2, raw_a)
    assert np.all(np.abs(lpa1 - lpa2) > 1e-5)
    # ... and log_prob_entropy sees it: the change in the joint log-prob is not only the state part
    noise = jnp.asarray(rng.normal(size=(6, OBS + ACT)), jnp.float32)
    lp1, ent1 = adv.log_prob_entropy(params, obs, jnp.concatenate([raw_s1, raw_a], -1), noise)
    lp2, ent2 = adv.log_prob_entropy(params, obs, jnp.concatenate([raw_s2, raw_a], -1), noise)
    lps1, lps2 = ref_normal_log_prob(logits_s, raw_s1), ref_normal_log_prob(logits_s, raw_s2)
    np.testing.assert_allclose(np_(lp2) - np_(lp1), 0.5 * ((lps2 - lps1) + (lpa2 - lpa1)),
                               rtol=1e-4, atol=1e-4)
    assert np.all(np.abs(np_(ent2) - np_(ent1)) > 1e-6)  # the action head's scale moved
    # changing raw_a alone leaves the state head untouched: difference = half the action part
    raw_a2 = raw_a + 0.5
    lp3, ent3 = adv.log_prob_entropy(params, obs, jnp.concatenate([raw_s1, raw_a2], -1), noise)
    np.testing.assert_allclose(np_(lp3) - np_(lp1), 0.5 * (ref_normal_log_prob(la1, raw_a2) - lpa1),
                               rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np_(ent3), np_(ent1), rtol=1e-6)


def test_two_head_log_prob_entropy_is_mean_of_heads(two_head):
    adv, params, obs = two_head
    rng = np.random.default_rng(16)
    raw = rng.normal(size=(6, OBS + ACT)) * 1.5
    raw_s, raw_a = raw[:, :OBS], raw[:, OBS:]
    # independent numpy forward, the action head conditioned on tanh(raw_s)
    _, ls, la = ref_two_head(params, np_(obs), np.tanh(raw_s))
    lp_s, lp_a = ref_normal_log_prob(ls, raw_s), ref_normal_log_prob(la, raw_a)
    noise = rng.normal(size=(6, OBS + ACT))
    h_s, h_a = ref_tanh_entropy(ls, noise[:, :OBS]), ref_tanh_entropy(la, noise[:, OBS:])
    lp, ent = adv.log_prob_entropy(params, obs, jnp.asarray(raw, jnp.float32), jnp.asarray(noise, jnp.float32))
    np.testing.assert_allclose(np_(lp), 0.5 * (lp_s + lp_a), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np_(ent), 0.5 * (h_s + h_a), rtol=1e-4, atol=1e-4)
    _, ent_gaussian = adv.log_prob_entropy(params, obs, jnp.asarray(raw, jnp.float32))
    np.testing.assert_allclose(np_(ent_gaussian), 0.5 * (ref_normal_entropy(ls) + ref_normal_entropy(la)),
                               rtol=1e-5, atol=1e-5)
    # not the sum
    assert np.all(np.abs(np_(lp) - (lp_s + lp_a)) > 1e-3)
    assert np.all(np.abs(np_(ent) - (h_s + h_a)) > 1e-3)


def test_two_head_sample_consistent_and_bounded(two_head):
    adv, params, obs = two_head
    obs_many = jnp.asarray(np.random.default_rng(17).normal(size=(64, OBS)) * 3.0, jnp.float32)
    for o in (obs, obs_many):
        a_s, a_a, raw, logp = adv.sample(params, o, jax.random.PRNGKey(5))
        assert a_s.shape == o.shape[:-1] + (OBS,) and a_a.shape == o.shape[:-1] + (ACT,)
        assert raw.shape == o.shape[:-1] + (OBS + ACT,) and logp.shape == o.shape[:-1]
        lp, _ = adv.log_prob_entropy(params, o, raw, jnp.zeros_like(raw))
        np.testing.assert_allclose(np_(logp), np_(lp), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np_(a_s), np.tanh(np_(raw[:, :OBS])), atol=1e-6)
        np.testing.assert_allclose(np_(a_a), np.tanh(np_(raw[:, OBS:])), atol=1e-6)  # so within [-1, 1]
    # the mode is the tanh of the means, the action mean conditioned on the state mode
    a_s, a_a = adv.mode(params, obs)
    _, ls, _ = ref_two_head(params, np_(obs), np.zeros((6, OBS)))
    ms = np.tanh(ls[:, :OBS])
    _, _, la = ref_two_head(params, np_(obs), ms)
    np.testing.assert_allclose(np_(a_s), ms, atol=1e-5)
    np.testing.assert_allclose(np_(a_a), np.tanh(la[:, :ACT]), atol=1e-5)


# ------------------------------------------------------------------ 7. single-head adversaries
@pytest.mark.parametrize("kind", ["action", "obs", "naive"])
def test_single_head_kinds_split(kind):
    adv = Adversary(kind, OBS, ACT, HID, HID)
    params = randomize_biases(adv.init(jax.random.PRNGKey(30)), 31)
    obs = jnp.asarray(np.random.default_rng(18).normal(size=(6, OBS)), jnp.float32)
    a_s, a_a, raw, logp = adv.sample(params, obs, jax.random.PRNGKey(6))
    size = {"action": ACT, "obs": OBS, "naive": OBS + ACT}[kind]
    assert adv.raw_size == size and raw.shape == (6, size)
    assert a_s.shape == (6, OBS) and a_a.shape == (6, ACT)
    sq = np.tanh(np_(raw))
    if kind == "action":
        assert np.all(np.asarray(a_s) == 0.0)
        np.testing.assert_allclose(np_(a_a), sq, atol=1e-6)
    elif kind == "obs":
        assert np.all(np.asarray(a_a) == 0.0)
        np.testing.assert_allclose(np_(a_s), sq, atol=1e-6)
    else:
        np.testing.assert_allclose(np_(a_s), sq[:, :OBS], atol=1e-6)
        np.testing.assert_allclose(np_(a_a), sq[:, OBS:], atol=1e-6)
    logits = ref_mlp(params["policy"]["params"], obs, len(HID) + 1)
    np.testing.assert_allclose(np_(logp), ref_normal_log_prob(logits, raw), rtol=1e-4, atol=1e-4)
    noise = jnp.asarray(np.random.default_rng(32).normal(size=(6, size)), jnp.float32)
    lp, ent = adv.log_prob_entropy(params, obs, raw, noise)
    np.testing.assert_allclose(np_(lp), np_(logp), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np_(ent), ref_tanh_entropy(logits, noise), rtol=1e-4, atol=1e-4)
    _, ent_gaussian = adv.log_prob_entropy(params, obs, raw)
    np.testing.assert_allclose(np_(ent_gaussian), ref_normal_entropy(logits), rtol=1e-5, atol=1e-5)
    # split of a known vector
    vec = jnp.arange(1, size + 1, dtype=jnp.float32)[None] / 10.0
    s_part, a_part = adv.split(vec)
    v = np_(vec)[0]
    exp_s = {"action": np.zeros(OBS), "obs": v, "naive": v[:OBS]}[kind]
    exp_a = {"action": v, "obs": np.zeros(ACT), "naive": v[OBS:]}[kind]
    np.testing.assert_array_equal(np_(s_part)[0], exp_s)
    np.testing.assert_array_equal(np_(a_part)[0], exp_a)


@pytest.mark.parametrize("target", ["obs", "action", "hybrid"])
def test_random_adversary(target):
    adv = Adversary("random", OBS, ACT, HID, HID, target=target)
    assert adv.init(jax.random.PRNGKey(0)) == {} and not adv.learned
    n = 20_000
    obs = jnp.ones((n, OBS), jnp.float32)
    a_s, a_a, raw, logp = adv.sample({}, obs, jax.random.PRNGKey(7))
    assert raw.shape == (n, OBS + ACT)
    np.testing.assert_array_equal(np.asarray(logp), np.zeros(n))
    parts = {"obs": (True, False), "action": (False, True), "hybrid": (True, True)}[target]
    for x, active, sl in ((a_s, parts[0], slice(0, OBS)), (a_a, parts[1], slice(OBS, None))):
        x = np_(x)
        if not active:
            assert np.all(x == 0.0)
            continue
        np.testing.assert_array_equal(x, np_(raw)[:, sl])  # not squashed: uniform itself
        assert x.min() >= -1.0 and x.max() <= 1.0
        assert x.min() < -0.99 and x.max() > 0.99
        np.testing.assert_allclose(x.mean(0), 0.0, atol=0.02)
        np.testing.assert_allclose(x.var(0), 1.0 / 3.0, atol=0.01)
        # roughly flat: each quarter of [-1, 1] holds about a quarter of the mass
        hist, _ = np.histogram(x.ravel(), bins=4, range=(-1, 1))
        np.testing.assert_allclose(hist / x.size, 0.25, atol=0.02)
    # a different key gives different noise; mode() stays random (its draw follows its key)
    b_s, b_a, _, _ = adv.sample({}, obs[:10], jax.random.PRNGKey(8))
    m_s, m_a = adv.mode({}, obs[:10], jax.random.PRNGKey(9))
    m2_s, m2_a = adv.mode({}, obs[:10], jax.random.PRNGKey(10))
    for drawn, first, mode, mode2, active in ((b_s, a_s, m_s, m2_s, parts[0]), (b_a, a_a, m_a, m2_a, parts[1])):
        if active:
            assert not np.allclose(np_(drawn), np_(first)[:10])
            assert not np.allclose(np_(mode), np_(mode2))
            assert np.all(np.abs(np_(mode)) <= 1.0)


def test_none_adversary():
    adv = Adversary("none", OBS, ACT)
    assert adv.init(jax.random.PRNGKey(0)) == {} and adv.raw_size == 0
    obs = jnp.ones((4, OBS), jnp.float32)
    a_s, a_a, raw, logp = adv.sample({}, obs, jax.random.PRNGKey(0))
    assert a_s.shape == (4, OBS) and a_a.shape == (4, ACT) and raw.shape == (4, 0)
    for x in (a_s, a_a, logp):
        assert np.all(np.asarray(x) == 0.0)
    m_s, m_a = adv.mode({}, obs)
    assert np.all(np.asarray(m_s) == 0.0) and np.all(np.asarray(m_a) == 0.0)
    with pytest.raises(ValueError):
        Adversary("bogus", OBS, ACT)


# ------------------------------------------------------------------- Game.act (no simulation)
def _stats_from(x):
    return update_stats(init_stats(x.shape[-1]), x)


def test_game_act_wiring():
    """The adversary sees its normalised true state; the protagonist its normalised perturbed one;
    the env gets clip(a + eta a_bar_a)."""
    prot_net = Protagonist(OBS, ACT, HID, HID)
    adv_net = Adversary("naive", OBS, ACT, HID, HID)
    rng = np.random.default_rng(19)
    obs = jnp.asarray(rng.normal(size=(6, OBS)) * 2.0 + 1.0, jnp.float32)
    prot = PlayerState(params=randomize_biases(prot_net.init(jax.random.PRNGKey(40)), 41),
                       opt_state=None, stats=_stats_from(jnp.asarray(rng.normal(size=(30, OBS)) * 3 + 2, jnp.float32)))
    adv = PlayerState(params=randomize_biases(adv_net.init(jax.random.PRNGKey(42)), 43),
                      opt_state=None, stats=_stats_from(jnp.asarray(rng.normal(size=(30, OBS)) * 0.5 - 1, jnp.float32)))
    kappa, eta = 0.3, 0.4
    game = Game(env=None, protagonist=prot_net, adversary=adv_net, eta=eta, kappa=kappa)
    fields, env_action = game.act(prot, adv, obs, jax.random.PRNGKey(10))
    a_s = np.tanh(np_(fields["raw_a"])[:, :OBS])
    a_a = np.tanh(np_(fields["raw_a"])[:, OBS:])
    np.testing.assert_allclose(np_(fields["obs_p"]), np_(obs) * (1 + kappa * a_s), rtol=1e-5, atol=1e-5)
    a = np.tanh(np_(fields["raw_p"]))
    np.testing.assert_allclose(np_(env_action), np.clip(a + eta * a_a, -1, 1), atol=1e-5)
    # the share of each budget spent, per environment
    np.testing.assert_allclose(np_(fields["obs_budget_used"]), np.abs(a_s).mean(-1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np_(fields["action_budget_used"]), np.abs(a_a).mean(-1), rtol=1e-5, atol=1e-6)
    # log-probs: evaluated on the normalised inputs each player sees
    s_mean, s_std = np_(adv.stats.mean), np.sqrt(np_(adv.stats.m2) / float(adv.stats.count))
    logits_a = ref_mlp(adv.params["policy"]["params"], (np_(obs) - s_mean) / s_std, len(HID) + 1)
    np.testing.assert_allclose(np_(fields["log_prob_a"]), ref_normal_log_prob(logits_a, fields["raw_a"]),
                               rtol=1e-4, atol=1e-4)
    p_mean, p_std = np_(prot.stats.mean), np.sqrt(np_(prot.stats.m2) / float(prot.stats.count))
    logits_p = ref_mlp(prot.params["policy"]["params"], (np_(fields["obs_p"]) - p_mean) / p_std, len(HID) + 1)
    np.testing.assert_allclose(np_(fields["log_prob_p"]), ref_normal_log_prob(logits_p, fields["raw_p"]),
                               rtol=1e-4, atol=1e-4)


def test_a_mean_acting_victim_takes_tanh_of_its_policy_mean():
    """victim_action='mean': the env gets clip(tanh(mu(normalised s_tilde)) + eta a_bar_a), with mu from
    a numpy forward pass; the adversary's draw is the same as against a sampling victim."""
    prot_net = Protagonist(OBS, ACT, HID, HID)
    adv_net = Adversary("two_head", OBS, ACT, HID, HID)
    rng = np.random.default_rng(23)
    obs = jnp.asarray(rng.normal(size=(5, OBS)) * 2.0, jnp.float32)
    prot = PlayerState(params=randomize_biases(prot_net.init(jax.random.PRNGKey(50)), 51),
                       opt_state=None, stats=_stats_from(jnp.asarray(rng.normal(size=(30, OBS)) * 2 + 1, jnp.float32)))
    adv = PlayerState(params=randomize_biases(adv_net.init(jax.random.PRNGKey(52)), 53),
                      opt_state=None, stats=_stats_from(jnp.asarray(rng.normal(size=(30, OBS)), jnp.float32)))
    kappa, eta, key = 0.3, 0.4, jax.random.PRNGKey(11)
    sampling = Game(env=None, protagonist=prot_net, adversary=adv_net, eta=eta, kappa=kappa)
    mean_acting = Game(env=None, protagonist=prot_net, adversary=adv_net, eta=eta, kappa=kappa, protagonist_mean=True)
    f_s, act_s = sampling.act(prot, adv, obs, key)
    f_m, act_m = mean_acting.act(prot, adv, obs, key)
    np.testing.assert_array_equal(np_(f_m["raw_a"]), np_(f_s["raw_a"]))
    np.testing.assert_array_equal(np_(f_m["obs_p"]), np_(f_s["obs_p"]))
    p_mean, p_std = np_(prot.stats.mean), np.sqrt(np_(prot.stats.m2) / float(prot.stats.count))
    logits_p = ref_mlp(prot.params["policy"]["params"], (np_(f_m["obs_p"]) - p_mean) / p_std, len(HID) + 1)
    a_a = np.tanh(np_(f_m["raw_a"])[:, OBS:])
    np.testing.assert_allclose(np_(act_m), np.clip(np.tanh(logits_p[:, :ACT]) + eta * a_a, -1, 1),
                               rtol=1e-5, atol=1e-5)
    assert not np.allclose(np_(act_m), np_(act_s), atol=1e-3)  # the sampling victim's action differs


# ------------------------------------------------------------------------------- 8. normaliser
def test_update_stats_matches_numpy_over_batches():
    rng = np.random.default_rng(21)
    d = 4
    loc, scale = np.array([5.0, -3.0, 0.0, 100.0]), np.array([3.0, 0.1, 1.0, 20.0])
    batches = [rng.normal(size=(n, d)) * scale + loc for n in (1, 7, 50, 3, 120)]
    batches.append(rng.normal(size=(2, 5, d)) * scale + loc)  # extra leading dims
    stats = init_stats(d)
    for b in batches:
        stats = update_stats(stats, jnp.asarray(b, jnp.float32))
    allx = np.concatenate([b.reshape(-1, d) for b in batches]).astype(np.float32).astype(np.float64)
    assert float(stats.count) == allx.shape[0]
    np.testing.assert_allclose(np_(stats.mean), allx.mean(0), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(np_(stats.m2) / float(stats.count), allx.var(0), rtol=1e-4)
    np.testing.assert_allclose(np_(std(stats)), allx.std(0), rtol=1e-4)
    x = rng.normal(size=(9, d)) * scale + loc
    out = np_(normalize(stats, jnp.asarray(x, jnp.float32)))
    np.testing.assert_allclose(out, (x - allx.mean(0)) / allx.std(0), rtol=1e-3, atol=1e-4)
    # disabled -> identity
    np.testing.assert_array_equal(np.asarray(normalize(stats, jnp.asarray(x, jnp.float32), False)),
                                  np.asarray(jnp.asarray(x, jnp.float32)))


def test_normalize_count_zero_is_identity():
    x = jnp.asarray(np.random.default_rng(22).normal(size=(5, 3)) * 7.0, jnp.float32)
    out = normalize(init_stats(3), x)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(x))
    np.testing.assert_array_equal(np.asarray(std(init_stats(3))), np.ones(3))


def test_normalize_constant_feature_is_finite():
    rng = np.random.default_rng(23)
    stats = init_stats(3)
    for n in (4, 9, 1):
        b = rng.normal(size=(n, 3))
        b[:, 1] = 2.5  # exactly representable constant
        b[:, 2] = 0.1  # constant with rounding in float32
        stats = update_stats(stats, jnp.asarray(b, jnp.float32))
    s = np_(std(stats))
    assert np.all(np.isfinite(s)) and np.all(s > 0)
    x = rng.normal(size=(6, 3))
    x[:, 1], x[:, 2] = 2.5, 0.1
    out = np.asarray(normalize(stats, jnp.asarray(x, jnp.float32)))
    assert np.all(np.isfinite(out))
    np.testing.assert_array_equal(out[:, 1], 0.0)
    # an off-constant value is large but finite
    x[:, 1] = 3.0
    assert np.all(np.isfinite(np.asarray(normalize(stats, jnp.asarray(x, jnp.float32)))))


# ----------------------------------------------------------------------------- 9. envs.select
def test_select_per_environment_mixed_ranks():
    E = 5
    rng = np.random.default_rng(24)
    done = np.array([1.0, 0.0, 0.0, 1.0, 0.0], np.float32)
    a = {"x": rng.normal(size=(E,)), "y": rng.normal(size=(E, 3)), "z": rng.normal(size=(E, 2, 4)),
         "i": rng.integers(0, 100, size=(E,)).astype(np.int32), "b": np.ones((E, 2), bool)}
    b = {"x": rng.normal(size=(E,)), "y": rng.normal(size=(E, 3)), "z": rng.normal(size=(E, 2, 4)),
         "i": rng.integers(100, 200, size=(E,)).astype(np.int32), "b": np.zeros((E, 2), bool)}
    ja = jax.tree_util.tree_map(jnp.asarray, a)
    jb = jax.tree_util.tree_map(jnp.asarray, b)
    for mask in (jnp.asarray(done), jnp.asarray(done > 0)):
        out = select(mask, ja, jb)
        for k in a:
            ref = np.stack([a[k][e] if done[e] > 0 else b[k][e] for e in range(E)])
            got = np.asarray(out[k])
            assert got.shape == ref.shape and got.dtype == np.asarray(ja[k]).dtype
            np.testing.assert_array_equal(got, ref.astype(got.dtype))
    # all done / none done
    np.testing.assert_array_equal(np.asarray(select(jnp.ones(E), ja, jb)["z"]), np.asarray(ja["z"]))
    np.testing.assert_array_equal(np.asarray(select(jnp.zeros(E), ja, jb)["z"]), np.asarray(jb["z"]))


def test_update_draws_entropy_noise_only_when_asked():
    """With entropy_noise, every minibatch step gets N(0, 1) noise of raw's shape, fresh each
    epoch (the tanh entropy estimate of suites/stability-tanh.toml rests on it)."""
    seen, drawn = [], []

    def loss_fn(params, flat):
        seen.append(sorted(flat))
        if "noise" in flat:
            assert flat["noise"].shape == flat["raw"].shape
            jax.debug.callback(lambda n: drawn.append(np.asarray(n)), flat["noise"], ordered=True)
        return jnp.sum(params["w"]) * 0.0 + jnp.mean(flat.get("noise", jnp.zeros(1)) ** 2), {}

    n_traj, steps, d, epochs, mbs = 64, 8, 3, 2, 2
    data = {"raw": jnp.zeros((n_traj, steps, d)), "obs": jnp.zeros((n_traj, steps, 1))}
    w = {"w": jnp.zeros(2)}
    player = PlayerState(params=w, opt_state=optax.sgd(0.1).init(w), stats=init_stats(1))
    for noise in (False, True):
        seen.clear()
        ppo.update(player, data, jax.random.PRNGKey(0), optimizer=optax.sgd(0.1), loss_fn=loss_fn,
                   num_epochs=epochs, num_minibatches=mbs, entropy_noise=noise)
        assert seen and all(("noise" in keys) == noise for keys in seen)
    jax.effects_barrier()
    assert len(drawn) == epochs * mbs and all(x.shape == (n_traj // mbs * steps, d) for x in drawn)
    per_epoch = [np.concatenate(drawn[e * mbs:(e + 1) * mbs]) for e in range(epochs)]
    for x in per_epoch:  # 1536 draws: mean within 4 standard errors of 0, variance near 1
        assert abs(x.mean()) < 4 / np.sqrt(x.size) and abs(x.var() - 1.0) < 0.15
    # fresh each epoch, not the same draws reshuffled
    assert not np.allclose(np.sort(per_epoch[0].ravel()), np.sort(per_epoch[1].ravel()))


def test_two_head_sample_draws_independent_noise_for_each_head():
    """raw = loc + scale*z with z ~ N(0, I) jointly over both heads: a key reused for the action
    head would copy the state head's noise, and the sampled law would not be the one scored."""
    adv = Adversary("two_head", OBS, ACT, HID, HID)
    params = randomize_biases(adv.init(jax.random.PRNGKey(20)), 21)
    obs = jnp.asarray(np.random.default_rng(13).normal(size=(OBS,)), jnp.float32)
    n = 4000
    keys = jax.random.split(jax.random.PRNGKey(11), n)
    _, _, raw, _ = jax.vmap(lambda k: adv.sample(params, obs, k))(keys)
    raw = np_(raw)
    raw_s, raw_a = raw[:, :OBS], raw[:, OBS:]
    _, ls, la = ref_two_head(params, np.broadcast_to(np_(obs), (n, OBS)), np.tanh(raw_s))
    (mu_s, sd_s), (mu_a, sd_a) = ref_loc_scale(ls), ref_loc_scale(la)
    z = np.concatenate([(raw_s - mu_s) / sd_s, (raw_a - mu_a) / sd_a], -1)
    np.testing.assert_allclose(z.mean(0), 0.0, atol=5.0 / np.sqrt(n))
    np.testing.assert_allclose(np.cov(z.T), np.eye(OBS + ACT), atol=0.08)


def test_tanh_entropy_gradient_reaches_loc_and_scale():
    """The bonus must train both the mean and the scale: dH/dmu = -2 tanh(u),
    dH/dsigma = 1/sigma - 2 tanh(u) noise, and dsigma/ds = sigmoid(s)."""
    rng = np.random.default_rng(33)
    logits = rng.normal(size=(7, 2 * ACT)) * 1.5
    noise = rng.normal(size=(7, ACT))
    g = jax.grad(lambda lg: jnp.sum(tanh_gaussian_entropy(lg, jnp.asarray(noise, jnp.float32))))(
        jnp.asarray(logits, jnp.float32))
    mu, sigma = ref_loc_scale(logits)
    s = logits[:, ACT:]
    u = mu + sigma * noise
    np.testing.assert_allclose(np_(g)[:, :ACT], -2.0 * np.tanh(u), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np_(g)[:, ACT:], (1.0 / sigma - 2.0 * np.tanh(u) * noise) / (1.0 + np.exp(-s)),
                               rtol=1e-4, atol=1e-5)


def test_small_scale_features_are_normalised_to_unit_scale():
    """A feature of std 1e-4 is a real signal (a joint near rest), not a constant: the std floor
    must sit below it, so the normalised feature has unit scale, as in brax."""
    rng = np.random.default_rng(34)
    x = rng.normal(size=(500, 2)) * np.array([1e-4, 2.0]) + np.array([0.5, -1.0])
    stats = update_stats(init_stats(2), jnp.asarray(x, jnp.float32))
    np.testing.assert_allclose(np_(std(stats)), x.astype(np.float32).astype(np.float64).std(0), rtol=1e-2)
    np.testing.assert_allclose(np_(normalize(stats, jnp.asarray(x, jnp.float32))).std(0), 1.0, rtol=2e-2)


def test_two_head_sum_reduction_is_the_joint_log_prob_and_entropy(two_head):
    # adversary_head_reduction = "sum": the joint policy's exact log-probability, log pi_s + log pi_a
    # (the action head conditioned on the sampled a_bar_s), against the same numpy reference.
    adv, params, obs = two_head
    summed = dataclasses.replace(adv, head_reduction="sum")
    rng = np.random.default_rng(26)
    raw = rng.normal(size=(6, OBS + ACT)) * 1.5
    _, ls, la = ref_two_head(params, np_(obs), np.tanh(raw[:, :OBS]))
    lp_s, lp_a = ref_normal_log_prob(ls, raw[:, :OBS]), ref_normal_log_prob(la, raw[:, OBS:])
    lp, ent = summed.log_prob_entropy(params, obs, jnp.asarray(raw, jnp.float32))
    np.testing.assert_allclose(np_(lp), lp_s + lp_a, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np_(ent), ref_normal_entropy(ls) + ref_normal_entropy(la), rtol=1e-5, atol=1e-5)
    a_s, a_a, raw_drawn, logp = summed.sample(params, obs, jax.random.PRNGKey(9))
    np.testing.assert_allclose(np_(logp), np_(summed.log_prob_entropy(params, obs, raw_drawn)[0]), rtol=1e-5, atol=1e-5)
    # the perturbation itself does not depend on the reduction
    b_s, b_a, raw_mean, _ = adv.sample(params, obs, jax.random.PRNGKey(9))
    np.testing.assert_array_equal(np_(a_s), np_(b_s))
    np.testing.assert_array_equal(np_(raw_drawn), np_(raw_mean))
    with pytest.raises(ValueError, match="valid"):
        Adversary("two_head", OBS, ACT, HID, HID, head_reduction="max")


def test_distribution_and_exact_kl_vs_numpy(two_head):
    # The trainer's exact KL(before || after): closed form over the whole raw vector, the two-head
    # action part conditioned on the sample's a_bar_s; checked against a Monte-Carlo estimate.
    from asabench.networks import gaussian_kl

    adv, params, obs = two_head
    other = randomize_biases(params, 27)
    rng = np.random.default_rng(28)
    raw = jnp.asarray(rng.normal(size=(6, OBS + ACT)), jnp.float32)
    loc0, s0 = adv.distribution(params, obs, raw)
    _, ls, la = ref_two_head(params, np_(obs), np.tanh(np_(raw)[:, :OBS]))
    ref_loc = np.concatenate([ls[:, :OBS], la[:, :ACT]], -1)
    ref_scale = np.concatenate([np.logaddexp(0, ls[:, OBS:]), np.logaddexp(0, la[:, ACT:])], -1) + 1e-3
    np.testing.assert_allclose(np_(loc0), ref_loc, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np_(s0), ref_scale, rtol=1e-5, atol=1e-5)
    loc1, s1 = adv.distribution(other, obs, raw)
    kl = np_(gaussian_kl(loc0, s0, loc1, s1))
    x = np_(loc0)[None] + np_(s0)[None] * rng.normal(size=(200_000,) + loc0.shape)
    logp = lambda m, s: np.sum(-0.5 * ((x - m) / s) ** 2 - np.log(s) - 0.5 * np.log(2 * np.pi), -1)  # noqa: E731
    mc = (logp(np_(loc0), np_(s0)) - logp(np_(loc1), np_(s1))).mean(0)
    np.testing.assert_allclose(kl, mc, rtol=0.05, atol=0.01)
    assert np.all(kl > 0)
    np.testing.assert_allclose(np_(gaussian_kl(loc0, s0, loc0, s0)), 0.0, atol=1e-6)
