"""How the tested formulas are wired together, against hand-made references.

test_math.py checks GAE, the normaliser and the perturbations one by one. These tests check what
connects them, where a bug would leave every formula test green: which observations each
player's normaliser learns from, that values are taken on normalised inputs, and what the
environment wrapper and the rollout hand to GAE (termination apart from the time limit, the
pre-reset final observation, rewards summed over the action repeat).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from asabench import ppo, trainer
from asabench.envs import TaskEnv
from asabench.networks import Adversary, Protagonist
from asabench.normalizer import init_stats, normalize, update_stats
from asabench.ppo import PlayerState
from asabench.rollout import Game, unroll
from conftest import tiny_config
from test_math import ref_gae


# ------------------------------------------------------- Trainer._update: normaliser and values
def _fake_traj(tr, rng):
    """A trajectory of the shape Trainer._update gets, with the two players' views far apart."""
    cfg = tr.cfg
    T, N, d = cfg.unroll_length, cfg.num_envs * cfg.num_unrolls, tr.env.obs_size
    obs_a = rng.normal(size=(T, N, d)) * np.array([1.0, 3.0, 0.5]) + np.array([0.0, -2.0, 4.0])
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    done = (rng.random((T, N)) < 0.25).astype(np.float32)
    term = done * (rng.random((T, N)) < 0.5)
    return {
        "obs_a": f32(obs_a), "obs_p": f32(obs_a * 2.0 + 3.0),  # what each player saw
        "final_obs": f32(obs_a + rng.normal(size=obs_a.shape)),
        "final_obs_p": f32((obs_a + rng.normal(size=obs_a.shape)) * 2.0 + 3.0),  # the protagonist's view of it
        "raw_p": f32(rng.normal(size=(T, N, tr.env.action_size))), "log_prob_p": f32(rng.normal(size=(T, N))),
        "raw_a": f32(rng.normal(size=(T, N, tr.adversary.raw_size))), "log_prob_a": f32(rng.normal(size=(T, N))),
        "reward": f32(rng.normal(size=(T, N))), "done": f32(done), "termination": f32(term),
    }


def test_each_player_normalises_its_own_view_and_values_normalised_inputs(monkeypatch):
    """The protagonist's statistics learn the perturbed view it saw, the adversary's the true
    state; both merge into the statistics they had; the update gets observations normalised with
    the merged statistics, and advantages from values of normalised inputs (numpy reference)."""
    cfg = tiny_config(method="asa", eta=0.05, kappa=0.05, reward_scaling=2.0)
    assert cfg.normalize_observations
    tr = trainer.make_train(cfg)
    rng = np.random.default_rng(5)
    traj = _fake_traj(tr, rng)
    boot = jnp.asarray(rng.normal(size=traj["obs_p"].shape[1:]) * 2.0 + 3.0, jnp.float32)
    state = tr.init(jax.random.PRNGKey(0))
    seen = {}

    def fake_update(player, data, key, **kw):  # what PPO's epochs would be handed
        seen["player"], seen["data"] = player, jax.tree.map(np.asarray, data)
        return player, {}

    monkeypatch.setattr(ppo, "update", fake_update)
    for name, net, obs_key, raw_key, logp_key, final_key, boot_obs, sign in (
            ("protagonist", tr.protagonist, "obs_p", "raw_p", "log_prob_p", "final_obs_p", boot, 1.0),
            ("adversary", tr.adversary, "obs_a", "raw_a", "log_prob_a", "final_obs", None, -1.0)):
        prior = rng.normal(size=(40, tr.env.obs_size)) * 1.5 - 1.0  # statistics from earlier iterations
        player = getattr(state, name).replace(stats=update_stats(init_stats(tr.env.obs_size),
                                                                 jnp.asarray(prior, jnp.float32)))
        tr._update(player, net, obs_key, raw_key, logp_key, final_key, traj, boot_obs, jax.random.PRNGKey(1), sign)
        got, data = seen["player"].stats, seen["data"]

        own = np.asarray(traj[obs_key], np.float64)
        both = np.concatenate([prior, own.reshape(-1, own.shape[-1])])
        mean, sd = both.mean(0), both.std(0)
        assert float(got.count) == len(both), name
        np.testing.assert_allclose(np.asarray(got.mean), mean, rtol=1e-4, atol=1e-5, err_msg=name)
        norm = lambda x: (np.asarray(x, np.float64) - mean) / sd  # noqa: E731
        # [N, T] trajectories for the minibatches, normalised with the merged statistics
        np.testing.assert_allclose(data["obs"], np.swapaxes(norm(own), 0, 1), rtol=1e-3, atol=1e-4, err_msg=name)

        V = lambda o: np.asarray(net.value(player.params, jnp.asarray(norm(o), jnp.float32)), np.float64)  # noqa: E731
        v, v_final = V(own), V(traj[final_key])
        done, term = np.asarray(traj["done"]), np.asarray(traj["termination"])
        if boot_obs is None:  # the adversary sees true states: V(final state) at every step
            next_v = v_final
        else:
            seen_next = np.concatenate([v[1:], V(boot_obs)[None]], 0)
            next_v = np.where(done > 0, v_final, seen_next)
        ref_adv, ref_tgt = ref_gae(sign * 2.0 * np.asarray(traj["reward"]), v, next_v, term, done * (1 - term),
                                   cfg.discounting, cfg.gae_lambda)
        np.testing.assert_allclose(data["advantages"], ref_adv.T, rtol=2e-4, atol=2e-4, err_msg=name)
        np.testing.assert_allclose(data["targets"], ref_tgt.T, rtol=2e-4, atol=2e-4, err_msg=name)
        np.testing.assert_array_equal(data["raw"], np.swapaxes(np.asarray(traj[raw_key]), 0, 1))


# ------------------------------------------------------------- TaskEnv and unroll on a stub task
@struct.dataclass
class StubState:
    obs: jnp.ndarray
    reward: jnp.ndarray
    done: jnp.ndarray
    t: jnp.ndarray
    limit: jnp.ndarray


class StubEnv:
    """Inner step j pays reward j and terminates once j reaches the state's `limit`; the
    observation is (j, the action it was given)."""

    observation_size = 2
    action_size = 1

    def reset(self, key):
        z = jnp.zeros((), jnp.float32)
        return StubState(obs=jnp.zeros(2, jnp.float32), reward=z, done=z, t=z, limit=jnp.full((), 1e9, jnp.float32))

    def step(self, state, action):
        t = state.t + 1.0
        return StubState(obs=jnp.stack([t, action[0]]), reward=t, done=(t >= state.limit).astype(jnp.float32),
                         t=t, limit=state.limit)


def test_task_env_and_unroll_hand_example():
    """Action repeat 2, a 3-agent-step time limit, 7 agent steps of three environments: A
    terminates at inner step 3 (mid-repeat), B never (it hits the time limit), C at inner step 6,
    the very step of its time limit (a termination, not a truncation)."""
    env = TaskEnv(StubEnv(), action_repeat=2, episode_length=6)
    assert env.episode_steps == 3
    first = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 3))
    first = first.replace(inner=first.inner.replace(limit=jnp.array([3.0, 1e9, 6.0], jnp.float32)))
    prot_net, adv_net = Protagonist(2, 1, (4,), (4,)), Adversary("naive", 2, 1, (4,), (4,))
    player = lambda net, k: PlayerState(params=net.init(jax.random.PRNGKey(k)), opt_state=None,  # noqa: E731
                                        stats=init_stats(2))
    game = Game(env, prot_net, adv_net, eta=0.0, kappa=0.0)
    end, traj, boot = unroll(game, player(prot_net, 1), player(adv_net, 2), first, first, jax.random.PRNGKey(3), 7)
    traj = jax.tree.map(np.asarray, traj)

    # Hand-derived: A's episodes are agent steps (1+2, 3 [4 masked]) = 6; B's and C's (1+2, 3+4, 5+6) = 21.
    reward = np.array([[3, 3, 3, 3, 3, 3, 3], [3, 7, 11, 3, 7, 11, 3], [3, 7, 11, 3, 7, 11, 3]], np.float32).T
    done = np.array([[0, 1, 0, 1, 0, 1, 0], [0, 0, 1, 0, 0, 1, 0], [0, 0, 1, 0, 0, 1, 0]], np.float32).T
    term = np.array([[0, 1, 0, 1, 0, 1, 0], [0, 0, 0, 0, 0, 0, 0], [0, 0, 1, 0, 0, 1, 0]], np.float32).T
    ep_return = np.array([[0, 6, 0, 6, 0, 6, 0], [0, 0, 21, 0, 0, 21, 0], [0, 0, 21, 0, 0, 21, 0]], np.float32).T
    np.testing.assert_array_equal(traj["reward"], reward)
    np.testing.assert_array_equal(traj["done"], done)
    np.testing.assert_array_equal(traj["termination"], term)
    np.testing.assert_array_equal(traj["ep_return"], ep_return)

    # The final observation is the state reached, before any reset: B's time limit at inner step 6,
    # C's termination at 6, A's termination at 3 plus the masked repeat (a terminal state's value
    # is never used). The next observation after an episode end is the start state.
    inner_t = np.array([[2, 4, 2, 4, 2, 4, 2], [2, 4, 6, 2, 4, 6, 2], [2, 4, 6, 2, 4, 6, 2]], np.float32).T
    np.testing.assert_array_equal(traj["final_obs"][..., 0], inner_t)
    seen_t = np.concatenate([np.zeros((1, 3)), np.where(done[:-1] > 0, 0.0, inner_t[:-1])], 0)
    np.testing.assert_array_equal(traj["obs_a"][..., 0], seen_t)
    np.testing.assert_array_equal(np.asarray(end.obs)[:, 0], inner_t[-1])
    np.testing.assert_array_equal(np.asarray(end.t), [1, 1, 1])

    # At zero budgets the protagonist sees the true state and its action reaches the environment.
    np.testing.assert_array_equal(traj["obs_p"], traj["obs_a"])
    np.testing.assert_allclose(traj["final_obs"][..., 1], np.tanh(traj["raw_p"][..., 0]), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(boot), np.asarray(end.obs))
    assert not traj["diverged"].any()


def test_the_protagonists_time_limit_bootstrap_sees_the_final_state_perturbed():
    """seen_final draws the adversary's state perturbation at each final state, as the protagonist
    would have seen it (numpy reference of s (1 + kappa clip(a_s))); the identity at kappa = 0."""
    from asabench.rollout import seen_final

    env = TaskEnv(StubEnv(), action_repeat=1, episode_length=4)
    prot_net, adv_net = Protagonist(2, 1, (4,), (4,)), Adversary("two_head", 2, 1, (4,), (4,))
    rng = np.random.default_rng(0)
    # Statistics far from (0, 1): the adversary must normalise its input as when acting.
    stats = update_stats(init_stats(2), jnp.asarray(rng.normal(size=(50, 2)) * [4.0, 0.5] + [3.0, -2.0], jnp.float32))
    adv = PlayerState(params=adv_net.init(jax.random.PRNGKey(2)), opt_state=None, stats=stats)
    final = jnp.asarray(rng.normal(size=(5, 3, 2)) * 3.0, jnp.float32)  # [T, N, obs]
    key = jax.random.PRNGKey(7)
    game = Game(env, prot_net, adv_net, eta=0.1, kappa=0.2)
    got = np.asarray(seen_final(game, adv, final, key))
    a_s = np.asarray(adv_net.sample(adv.params, normalize(adv.stats, final, True), key)[0])
    ref = np.asarray(final) * (1.0 + 0.2 * np.clip(a_s, -1.0, 1.0))
    np.testing.assert_allclose(got, ref, rtol=1e-6)
    assert np.abs(got - np.asarray(final)).max() > 1e-3  # it is perturbed...
    assert np.all(np.abs(got - np.asarray(final)) <= 0.2 * np.abs(np.asarray(final)) + 1e-6)  # ...within kappa
    clean = Game(env, prot_net, adv_net, eta=0.0, kappa=0.0)
    np.testing.assert_array_equal(np.asarray(seen_final(clean, adv, final, key)), np.asarray(final))
    unnormalised = np.asarray(adv_net.sample(adv.params, final, key)[0])
    assert np.abs(unnormalised - a_s).max() > 1e-3  # so the reference above tells the two apart
    # The trainer skips the draw for adversaries that cannot touch the observation.
    kinds = {(k, t): Adversary(k, 2, 1, target=t).perturbs_obs
             for k, t in (("none", "hybrid"), ("action", "hybrid"), ("random", "action"), ("random", "obs"),
                          ("random", "hybrid"), ("obs", "hybrid"), ("naive", "hybrid"), ("two_head", "hybrid"))}
    assert [k for k, on in kinds.items() if not on] == [("none", "hybrid"), ("action", "hybrid"), ("random", "action")]


def test_an_iteration_bootstraps_the_protagonist_from_the_perturbed_final_state(monkeypatch):
    """The compiled iteration hands the protagonist's update seen_final's view of the final states
    and the adversary's update the true ones (read out of the program by a debug callback)."""
    finals, keys = {}, {}
    real = trainer.Trainer._update

    def spy(self, player, net, obs_key, raw_key, logp_key, final_key, traj, *rest):
        keys[obs_key] = (raw_key, logp_key, final_key)
        record = lambda seen, true: finals.__setitem__(obs_key, (final_key, np.asarray(seen), np.asarray(true)))  # noqa: E731
        jax.debug.callback(record, traj[final_key], traj["final_obs"])
        return real(self, player, net, obs_key, raw_key, logp_key, final_key, traj, *rest)

    monkeypatch.setattr(trainer.Trainer, "_update", spy)
    # A program of this shape compiled by an earlier test would not be traced again (no spy), and
    # the spied one must not serve later tests.
    trainer._trainer_for_shape.cache_clear()
    cfg = tiny_config(method="asa", eta=0.1, kappa=0.2)
    tr = trainer.make_train(cfg)
    state = tr.init_seeds(trainer.seed_keys([0]))
    state, _ = tr.iterate(state, trainer.PROTAGONIST)
    state, _ = tr.iterate(state, trainer.ADVERSARY)
    jax.block_until_ready(state)
    (key_p, seen_p, true_p), (key_a, seen_a, true_a) = finals["obs_p"], finals["obs_a"]
    assert (key_p, key_a) == ("final_obs_p", "final_obs")
    # each player's PPO ratio uses the log-probs and raw actions of its own policy
    assert keys == {"obs_p": ("raw_p", "log_prob_p", "final_obs_p"), "obs_a": ("raw_a", "log_prob_a", "final_obs")}
    assert np.abs(seen_p - true_p).max() > 1e-4 and np.all(np.abs(seen_p - true_p) <= 0.2 * np.abs(true_p) + 1e-5)
    np.testing.assert_array_equal(seen_a, true_a)
    trainer._trainer_for_shape.cache_clear()


# ------------------------------------------------- a simulation that diverges (a NaN state) ends
class DivergingEnv(StubEnv):
    """StubEnv whose state turns NaN at inner step `limit`, as a blown-up MJX simulation does: NaN
    observation and reward, and done, as Playground's DM Control tasks mark a NaN state; a NaN state
    stays NaN."""

    def step(self, state, action):
        t = state.t + 1.0
        bad = (t >= state.limit) | jnp.isnan(state.obs[0])
        nan = jnp.full((), jnp.nan, jnp.float32)
        obs = jnp.where(bad, nan, jnp.stack([t, action[0]]))
        return StubState(obs=obs, reward=jnp.where(bad, nan, t), done=bad.astype(jnp.float32), t=t, limit=state.limit)


def _diverging_game(limits):
    env = TaskEnv(DivergingEnv(), action_repeat=2, episode_length=6)
    first = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), len(limits)))
    first = first.replace(inner=first.inner.replace(limit=jnp.asarray(limits, jnp.float32)))
    prot_net, adv_net = Protagonist(2, 1, (4,), (4,)), Adversary("naive", 2, 1, (4,), (4,))
    player = lambda net, k: PlayerState(params=net.init(jax.random.PRNGKey(k)), opt_state=None,  # noqa: E731
                                        stats=init_stats(2))
    return Game(env, prot_net, adv_net, eta=0.0, kappa=0.0), first, player(prot_net, 1), player(adv_net, 2)


def test_a_diverged_simulation_ends_its_episode_unpaid_and_leaves_everything_finite():
    """A diverges at inner step 3 (mid-repeat of agent step 2), B never: A's agent step 2 is a
    termination paying nothing (inner steps 3 and 4 are NaN), its episode return is 1+2, and its
    final observation is finite, so that GAE's (1 - termination) * V(final) is 0 and not NaN."""
    game, first, prot, adv = _diverging_game([3.0, 1e9])
    _, traj, _ = unroll(game, prot, adv, first, first, jax.random.PRNGKey(3), 4)
    traj = jax.tree.map(np.asarray, traj)
    np.testing.assert_array_equal(traj["reward"], np.array([[3, 0, 3, 0], [3, 7, 11, 3]], np.float32).T)
    np.testing.assert_array_equal(traj["termination"], np.array([[0, 1, 0, 1], [0, 0, 0, 0]], np.float32).T)
    np.testing.assert_array_equal(traj["diverged"], np.array([[0, 1, 0, 1], [0, 0, 0, 0]], np.float32).T)
    np.testing.assert_array_equal(traj["ep_return"], np.array([[0, 3, 0, 3], [0, 0, 21, 0]], np.float32).T)
    for k, v in traj.items():
        assert np.all(np.isfinite(v)), k
    v = np.ones_like(traj["reward"])
    adv_, tgt = ppo.compute_gae(jnp.asarray(traj["reward"]), v, v, traj["termination"], traj["done"], 0.9, 0.95)
    assert np.all(np.isfinite(np.asarray(adv_))) and np.all(np.isfinite(np.asarray(tgt)))


def test_evaluation_return_of_a_diverged_episode_is_what_it_earned_before():
    """Evaluation runs no auto-reset, so a diverged episode keeps stepping its NaN state after it
    ended; its return is the reward before the divergence (1+2 for A, 1+...+6 for B), not NaN."""
    from asabench.evaluation import episode_returns

    game, first, prot, adv = _diverging_game([3.0, 1e9])
    # episode_returns resets by key; the stub's reset has no limit, so give each episode its own
    game.env.env.reset = lambda key: first.inner.replace(  # noqa: E731
        limit=jnp.where(key[-1] % 2 == 0, 3.0, 1e9).astype(jnp.float32), obs=jnp.zeros(2, jnp.float32),
        reward=jnp.zeros((), jnp.float32), done=jnp.zeros((), jnp.float32), t=jnp.zeros((), jnp.float32))
    keys = jax.random.split(jax.random.PRNGKey(1), 9)
    limits = np.where(np.asarray(keys[1:])[:, -1] % 2 == 0, 3.0, 1e9)
    got = np.asarray(episode_returns(game, prot, adv, jax.random.PRNGKey(1), 8))
    np.testing.assert_array_equal(got, np.where(limits == 3.0, 3.0, 21.0))
    # and each episode that diverged is flagged, so the stored cell can say its returns stop short
    from asabench.evaluation import episode_outcomes

    returns, diverged = map(np.asarray, episode_outcomes(game, prot, adv, jax.random.PRNGKey(1), 8))
    np.testing.assert_array_equal(returns, got)
    np.testing.assert_array_equal(diverged, limits == 3.0)
    assert 0 < (limits == 3.0).sum() < 8  # both kinds of episode are in the test


def test_a_training_iteration_with_diverging_environments_carries_on_and_counts_them(monkeypatch):
    """Brax and Playground treat a NaN state as a termination and train on; so does the trainer.
    The iteration's parameters and losses stay finite, and `diverged` counts the episodes."""
    from asabench import tasks

    class Diverging5(DivergingEnv):  # diverges at inner step 5 of every episode
        observation_size = 2

        def reset(self, key):
            return super().reset(key).replace(limit=jnp.full((), 5.0, jnp.float32))

    monkeypatch.setattr(tasks, "load_env", lambda name, impl="jax": Diverging5())
    cfg = tiny_config(method="asa", eta=0.05, kappa=0.05, action_repeat=1)
    tr = trainer.make_train(cfg)
    state = tr.init_seeds(trainer.seed_keys([0]))
    for it in range(2):
        state, m = tr.iterate(state, tr.phase(it))
        m = jax.device_get(m)
        assert bool(m["finite"][0]), m
        assert int(m["diverged"][0]) == int(m["episodes"][0]) > 0
    for leaf in jax.tree_util.tree_leaves(jax.device_get((state.protagonist.params, state.adversary.params))):
        assert np.all(np.isfinite(leaf))


def test_compile_together_returns_each_program_compiled_in_order(monkeypatch):
    from asabench import compiling

    fns = [jax.jit(lambda x, k=k: jnp.sin(x) * k + k) for k in range(5)]
    x = jnp.linspace(0.0, 1.0, 7)
    for threads in (1, 3):  # fewer threads than programs: a pool that queues them
        monkeypatch.setattr(compiling, "MAX_THREADS", threads)
        compiled = compiling.compile_together([f.lower(jax.ShapeDtypeStruct(x.shape, x.dtype)) for f in fns])
        assert len(compiled) == 5
        for k, c in enumerate(compiled):
            np.testing.assert_allclose(np.asarray(c(x)), np.sin(np.asarray(x)) * k + k, rtol=1e-6)
    assert compiling.compile_together([]) == []
