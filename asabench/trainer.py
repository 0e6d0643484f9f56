"""make_train(cfg) -> Trainer: the whole training iteration as one jit-compiled program.

One iteration = `num_unrolls` joint rollouts (auto-resetting from a pool of initial states), advantages, and
all epochs and minibatches for whichever player learns in this iteration. Seeds are a vmap
axis: the program takes a TrainState whose every leaf has a leading seed dimension.

Alternating optimisation (paper Section 4.2, as RARL): in a protagonist phase the adversary's
parameters are fixed, and the other way round. The phase is an argument of the compiled program
(not a Python branch), so both phases share one compilation.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings

import jax
import jax.numpy as jnp
from flax import struct

from asabench import evaluation, ppo, tasks
from asabench.config import TrainConfig
from asabench.envs import EnvState, TaskEnv
from asabench.methods import get_method
from asabench.networks import Adversary, Protagonist, gaussian_kl
from asabench.normalizer import init_stats, normalize, update_stats
from asabench.ppo import PlayerState
from asabench.rollout import Game, seen_final, unroll

PROTAGONIST, ADVERSARY = 0, 1
SATURATED = 0.95  # |a_bar| above this counts as spending the whole budget (attack/*_saturation)

# CPU backends cannot donate buffers; the donation still pays on GPU, so only silence the notice.
warnings.filterwarnings("ignore", message="Some donated buffers were not usable")


@struct.dataclass
class TrainState:
    protagonist: PlayerState
    adversary: PlayerState
    env_state: EnvState
    reset_pool: EnvState
    """Initial states that finished environments restart from (drawn once, as brax does: a
    fresh reset every iteration costs CheetahRun's 200-step stabilisation each time)."""
    key: jax.Array
    iteration: jnp.ndarray
    last_return: jnp.ndarray
    """Mean return of the latest training episodes to finish (NaN before any has)."""


def _tmap(f, tree):
    return jax.tree_util.tree_map(f, tree)


class Trainer:
    """Holds the compiled programs for one config; build with `make_train`."""

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        self.method = get_method(cfg.method)
        self.env = TaskEnv(tasks.load_env(cfg.env, cfg.impl), cfg.action_repeat, cfg.episode_length)
        d_s, d_a = self.env.obs_size, self.env.action_size
        self.protagonist = Protagonist(d_s, d_a, cfg.policy_hidden_layer_sizes, cfg.value_hidden_layer_sizes)
        self.adversary = Adversary(self.method.adversary, d_s, d_a, cfg.adversary_hidden_layer_sizes,
                                   cfg.value_hidden_layer_sizes, head_reduction=cfg.adversary_head_reduction)
        self.game = Game(self.env, self.protagonist, self.adversary, cfg.eta, cfg.kappa, cfg.normalize_observations,
                         protagonist_mean=bool(cfg.frozen_protagonist) and cfg.victim_action == "mean")
        self.clean_game = Game(self.env, self.protagonist, Adversary("none", d_s, d_a), 0.0, 0.0,
                               cfg.normalize_observations)
        self.optimizer = ppo.make_optimizer(cfg.learning_rate, cfg.max_grad_norm)
        self.protagonist_learns = not cfg.frozen_protagonist
        self.adversary_learns = self.adversary.learned
        # Budgets are inputs, not constants, so every budget of a method shares one program.
        self._iterate = jax.jit(jax.vmap(self._iteration, in_axes=(0, None, None, None)), donate_argnums=0)
        self.evaluate = jax.jit(jax.vmap(self._evaluate))
        self.init_seeds = jax.jit(jax.vmap(self.init))
        self.init_players_seeds = jax.jit(jax.vmap(self.init_players))

    def iterate(self, state: TrainState, phase: int):
        """One training iteration for every seed: -> (state, metrics). Donates `state`."""
        return self._iterate(*self.iterate_args(state, phase))

    def iterate_args(self, state: TrainState, phase: int) -> tuple:
        """The iteration program's arguments (`_iterate.lower(*args)` compiles it ahead of time)."""
        return state, jnp.int32(phase), jnp.float32(self.cfg.eta), jnp.float32(self.cfg.kappa)

    def compiled_programs(self) -> int:
        """How many iteration programs have been compiled (1 after any number of iterations)."""
        return self._iterate._cache_size()

    # -- schedule ----------------------------------------------------------------------------
    def phase(self, iteration: int) -> int:
        """Which player learns at a given iteration."""
        if not self.adversary_learns:
            return PROTAGONIST
        if not self.protagonist_learns:
            return ADVERSARY
        cycle = self.cfg.protagonist_phase + self.cfg.adversary_phase
        return PROTAGONIST if iteration % cycle < self.cfg.protagonist_phase else ADVERSARY

    # -- state -------------------------------------------------------------------------------
    def _player(self, params) -> PlayerState:
        return PlayerState(params=params, opt_state=self.optimizer.init(params),
                           stats=init_stats(self.env.obs_size))

    def _players(self, k_p, k_a) -> tuple[PlayerState, PlayerState]:
        return self._player(self.protagonist.init(k_p)), self._player(self.adversary.init(k_a))

    def init_players(self, key) -> tuple[PlayerState, PlayerState]:
        """The players `init(key)` starts from, without the environment's reset: an evaluation
        of untrained players (the bench's eval row) then skips compiling the reset twice."""
        k_p, k_a, _, _ = jax.random.split(key, 4)
        return self._players(k_p, k_a)

    def init(self, key) -> TrainState:
        k_p, k_a, k_env, key = jax.random.split(key, 4)
        protagonist, adversary = self._players(k_p, k_a)
        k_env, k_pool = jax.random.split(k_env)
        n = self.cfg.num_envs
        # One reset program looped twice, not two call sites: a reset can be long (CheetahRun's
        # settles for 200 physics steps) and XLA compiles each call site apart. Each env keeps the
        # key it had and the batch stays n.
        keys = jnp.stack([jax.random.split(k_env, n), jax.random.split(k_pool, n)])
        both = jax.lax.map(jax.vmap(self.env.reset), keys)
        env_state = jax.tree.map(lambda x: x[0], both)
        reset_pool = jax.tree.map(lambda x: x[1], both)
        return TrainState(protagonist=protagonist, adversary=adversary, env_state=env_state,
                          reset_pool=reset_pool, key=key, iteration=jnp.zeros((), jnp.int32),
                          last_return=jnp.full((), jnp.nan, jnp.float32))

    # -- one iteration -----------------------------------------------------------------------
    def _advantages(self, player: PlayerState, value_fn, obs, final_obs, boot_obs, traj, sign):
        cfg = self.cfg
        norm = lambda x: normalize(player.stats, x, cfg.normalize_observations)  # noqa: E731
        v = value_fn(player.params, norm(obs))
        v_final = value_fn(player.params, norm(final_obs))
        if boot_obs is None:
            # The adversary sees the true state, so V(final_obs) is exact at every step.
            next_v = v_final
        else:
            v_seen = jnp.concatenate([v[1:], value_fn(player.params, norm(boot_obs))[None]], 0)
            # At an episode end the next observation seen is a reset one; bootstrap from the true
            # final state instead (the time-limit bootstrap; terminations drop it in GAE).
            next_v = jnp.where(traj["done"] > 0, v_final, v_seen)
        rewards = sign * cfg.reward_scaling * traj["reward"]
        return ppo.compute_gae(rewards, v, next_v, traj["termination"], traj["done"],
                               cfg.discounting, cfg.gae_lambda)

    def _update(self, player: PlayerState, net, obs_key, raw_key, logp_key, final_key, traj, boot_obs, key, sign):
        cfg = self.cfg
        if cfg.normalize_observations:
            player = player.replace(stats=update_stats(player.stats, traj[obs_key]))
        adv, targets = self._advantages(player, net.value, traj[obs_key], traj[final_key], boot_obs, traj, sign)
        data = {"obs": normalize(player.stats, traj[obs_key], cfg.normalize_observations),
                "raw": traj[raw_key], "log_prob": traj[logp_key], "advantages": adv, "targets": targets}
        data = _tmap(lambda x: jnp.swapaxes(x, 0, 1), data)  # [N, T, ...] trajectories
        loss_fn = lambda p, b: ppo.ppo_loss(  # noqa: E731
            p, b, log_prob_entropy=net.log_prob_entropy, value=net.value,
            clipping_epsilon=cfg.clipping_epsilon, vf_cost=cfg.vf_cost, entropy_cost=cfg.entropy_cost,
            normalize_advantage=cfg.normalize_advantage)
        updated, metrics = ppo.update(player, data, key, optimizer=self.optimizer, loss_fn=loss_fn,
                                      num_epochs=cfg.num_updates_per_batch, num_minibatches=cfg.num_minibatches,
                                      entropy_noise=cfg.entropy_estimator == "tanh")
        metrics.update(self._policy_change(net, player.params, updated.params, data))
        return updated, metrics

    def _policy_change(self, net, old_params, new_params, data):
        """The exact KL(before || after) of this update over the iteration's batch, and the updated
        policy's mean log-std. PPO's approx_kl is a minibatch estimate taken during the epochs and,
        for the two-head adversary with the paper's mean, of half the joint log-ratio; this is the
        trust region the update actually moved (issue 43). The adversary's log-std is also given
        per perturbed part: a std far above 1 means its tanh outputs saturate at the budget's edge."""
        obs = data["obs"].reshape((-1,) + data["obs"].shape[2:])
        raw = data["raw"].reshape((-1,) + data["raw"].shape[2:])
        loc0, scale0 = net.distribution(old_params, obs, raw)
        loc1, scale1 = net.distribution(new_params, obs, raw)
        log_std = jnp.log(scale1)
        out = {"kl": jnp.mean(gaussian_kl(loc0, scale0, loc1, scale1)), "log_std": jnp.mean(log_std)}
        if net is self.adversary:
            part_s, part_a = net.split(log_std)
            if net.perturbs_obs:
                out["log_std_obs"] = jnp.mean(part_s)
            if net.kind != "obs":
                out["log_std_action"] = jnp.mean(part_a)
        return out

    def _saturation(self, raw_a):
        """The fraction of the adversary's outputs with |a_bar| > 0.95, per part: how often it spends
        its whole budget (a learned adversary's raw output is pre-tanh, a random one's is a_bar)."""
        if not self.adversary.learned and self.adversary.kind != "random":
            z = jnp.zeros(())
            return z, z
        a_bar = raw_a if self.adversary.kind == "random" else jnp.tanh(raw_a)
        a_s, a_a = self.adversary.split(a_bar)
        frac = lambda x: jnp.mean(jnp.abs(x) > SATURATED) if x.shape[-1] else jnp.zeros(())  # noqa: E731
        return frac(a_s), frac(a_a)

    def _maybe(self, pred, fn, player):
        out_shape = jax.eval_shape(fn, player)
        skip = lambda p: (p, _tmap(lambda s: jnp.zeros(s.shape, s.dtype), out_shape[1]))  # noqa: E731
        return jax.lax.cond(pred, fn, skip, player)

    def _iteration(self, state: TrainState, phase, eta, kappa):
        cfg = self.cfg
        game = dataclasses.replace(self.game, eta=eta, kappa=kappa)
        # k_seen came last, so that (partitionable threefry) the other four kept the values they had.
        key, k_roll, k_p, k_a, k_seen = jax.random.split(state.key, 5)
        first_state = state.reset_pool
        prot, adv = state.protagonist, state.adversary

        def one(env_state, k):
            env_state, traj, boot = unroll(game, prot, adv, env_state, first_state, k, cfg.unroll_length)
            return env_state, (traj, boot)

        env_state, (traj, boot) = jax.lax.scan(one, state.env_state, jax.random.split(k_roll, cfg.num_unrolls))
        u, t, e = traj["reward"].shape
        traj = _tmap(lambda x: jnp.swapaxes(x, 0, 1).reshape((t, u * e) + x.shape[3:]), traj)
        boot = boot.reshape((u * e,) + boot.shape[2:])

        metrics = {}
        if self.protagonist_learns:
            rollout_adv = adv  # the adversary that made the rollout, before any update below

            def fn(p):
                # The time-limit bootstrap values the final state as the protagonist would have seen
                # it, perturbed like every other state it saw (and like `boot`). Batched over the
                # iteration's steps, inside the protagonist's branch; skipped where nothing perturbs
                # observations.
                final_p = (seen_final(game, rollout_adv, traj["final_obs"], k_seen) if self.adversary.perturbs_obs
                           else traj["final_obs"])
                return self._update(p, self.protagonist, "obs_p", "raw_p", "log_prob_p", "final_obs_p",
                                    {**traj, "final_obs_p": final_p}, boot, k_p, 1.0)

            prot, m = self._maybe(phase == PROTAGONIST, fn, prot) if self.adversary_learns else fn(prot)
            metrics.update({f"protagonist/{k}": v for k, v in m.items()})
        if self.adversary_learns:
            def fn(p):
                return self._update(p, self.adversary, "obs_a", "raw_a", "log_prob_a", "final_obs", traj, None, k_a, -1.0)

            adv, m = self._maybe(phase == ADVERSARY, fn, adv) if self.protagonist_learns else fn(adv)
            metrics.update({f"adversary/{k}": v for k, v in m.items()})

        episodes = traj["done"].sum()
        mean_return = traj["ep_return"].sum() / jnp.maximum(episodes, 1.0)
        last_return = jnp.where(episodes > 0, mean_return, state.last_return)
        finite = jnp.array(True)
        for tree in (prot.params, adv.params, metrics):
            for leaf in jax.tree_util.tree_leaves(tree):
                finite = finite & jnp.all(jnp.isfinite(leaf))
        sat_s, sat_a = self._saturation(traj["raw_a"])
        metrics.update(train_return=last_return, episodes=episodes, finite=finite, diverged=traj["diverged"].sum(),
                       **{"attack/obs_budget_used": traj["obs_budget_used"].mean(),
                          "attack/action_budget_used": traj["action_budget_used"].mean(),
                          "attack/obs_saturation": sat_s, "attack/action_saturation": sat_a})
        new = TrainState(protagonist=prot, adversary=adv, env_state=env_state, reset_pool=state.reset_pool, key=key,
                         iteration=state.iteration + 1, last_return=last_return)
        return new, metrics

    def _evaluate(self, state: TrainState, key):
        """Clean (unperturbed) deterministic returns of the protagonist."""
        return evaluation.episode_returns(self.clean_game, state.protagonist, state.adversary, key,
                                          self.cfg.num_eval_envs)


# Fields that do not change the compiled programs: runs differing only in these share a Trainer.
_RUNTIME_FIELDS = {"eta": 0.0, "kappa": 0.0, "num_timesteps": 1, "num_evals": 0, "checkpoint_every": 1}


def make_train(cfg: TrainConfig) -> Trainer:
    """A Trainer for `cfg`, reusing the compiled programs of any earlier config of the same shape."""
    shape = dataclasses.replace(cfg, frozen_protagonist="frozen" if cfg.frozen_protagonist else "",
                                **_RUNTIME_FIELDS)
    return _bind(_trainer_for_shape(shape), cfg)


@functools.lru_cache(maxsize=32)
def _trainer_for_shape(shape: TrainConfig) -> Trainer:
    return Trainer(shape)


def _bind(base: Trainer, cfg: TrainConfig) -> Trainer:
    """A shallow copy of `base` that sees `cfg` (its budgets and schedule) but shares the programs."""
    bound = object.__new__(Trainer)
    bound.__dict__.update(base.__dict__)
    bound.cfg = cfg
    return bound


def seed_keys(seeds):
    return jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])


