"""The Robust Sarsa (RS) attack of Zhang et al. 2020 (SA-MDP), in the multiplicative budget
(or the additive one, `SarsaAdversary.threat`).

RS needs no access to the victim's critic, only to its policy network and to the environment:
1. Learn Q^pi(s, a) of the frozen victim pi by on-policy TD on its own clean rollouts
   (SARSA(lambda): the lambda-return of the actions it actually took, bootstrapped from Q at the
   next state and the next action it takes; a time limit bootstraps from the true final state, a
   termination does not), with a robustness regulariser that keeps Q smooth in the action:
   reg * mean((Q(s, a + d*) - Q(s, a))^2), d* found by projected sign-gradient ascent in the
   ||d||_inf <= eps ball (a PGD bound on the inner max, where SA_PPO uses auto_LiRPA's IBP/CROWN
   bounds). As in SA_PPO, eps ramps up from 0 over the second third of training and the learning
   rate decays linearly to 0 over the last third.
2. Attack: at each step choose delta in [-1, 1]^d_s minimising Q(s, mu(s (1 + kappa delta))), mu the
   victim's mean action, by projected sign-gradient steps through the victim's policy from random
   starts (several restarts), keeping the best iterate per state. The hybrid variant also picks
   a_bar_a in [-1, 1]^d_a jointly, minimising Q(s, clip(mu + eta a_bar_a)) (the clip is
   straight-through, so a saturated action still has a gradient).

Q(s, a) = scale * MLP([normalize(stats, s), a]), with its own running observation statistics and a
fixed scale (mean |reward| times the effective horizon, set from the first rollout) so that the
network regresses O(1) targets. `train_sarsa` is one jitted program (a `lax.scan` over iterations);
`make_sarsa_trainer` gives the traceable function, which vmaps over victim seeds.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import optax

from asabench.envs import TaskEnv, select
from asabench.networks import MLP, Protagonist
from asabench.normalizer import init_stats, normalize, std, update_stats
from asabench.perturbation import perturb_observation
from asabench.ppo import PlayerState, compute_gae

TARGETS = ("obs", "hybrid")
THREATS = ("multiplicative", "additive")


@dataclass(frozen=True)
class SarsaConfig:
    steps: int = 4_000_000
    """Agent steps of the victim's clean rollouts that train Q (all environments together)."""
    num_envs: int = 512
    """Parallel environments in each Q-training rollout."""
    unroll: int = 32
    """Agent steps per environment per iteration (an iteration fits Q to num_envs * unroll transitions)."""
    lr: float = 3e-4
    """Adam learning rate of Q (constant for 2/3 of training, then linearly down to 0, as SA_PPO)."""
    discount: float | None = None
    """Discount of Q; None takes the victim's (train_sarsa's `discount`)."""
    td_lambda: float = 0.95
    """Lambda of the SARSA(lambda) targets (0: one-step SARSA as in SA_PPO, slower to propagate)."""
    epochs: int = 4
    """Passes over each iteration's transitions."""
    minibatches: int = 8
    """Minibatches per pass."""
    reg: float = 1.0
    """Weight of the robustness regulariser, in units of the (scaled) TD loss (SA_PPO's sarsa_reg).
    Kept mild: on the test CartpoleBalance victim, stronger smoothing made a weaker attack (kappa
    0.3: reg 0, 1, 100, 1e4 left returns of 81, 83, 91, 167); SA_PPO scans (reg, eps) per victim
    and reports the strongest attack."""
    reg_eps: float = 0.05
    """Radius of the regulariser's L_inf ball in the action, which lies in [-1, 1] (SA_PPO's sarsa_eps)."""
    reg_steps: int = 2
    """Sign-gradient ascent steps of the regulariser's inner max, from a random point of the ball."""
    q_hidden: tuple[int, ...] = (256, 256)
    """Q network MLP (tanh activations)."""
    victim_action: str = "sample"
    """How the victim acts in the rollouts Q learns from: 'sample' (its stochastic policy, so Q sees
    how the return depends on the action; SA_PPO's default) or 'mean' (Q of the mean-action policy
    an evaluation runs, but only the regulariser and generalisation shape it off that action)."""
    max_grad_norm: float = 1.0
    """Global gradient-norm clip of Q's updates."""
    attack_steps: int = 10
    """Projected sign-gradient steps of the attack, per restart."""
    attack_step_size: float = 0.2
    """Attack step, as a fraction of the [-1, 1] box's half-width."""
    attack_restarts: int = 4
    """Random starts of the attack; the lowest-Q iterate over all of them is kept, per state."""

    @property
    def iterations(self) -> int:
        return max(1, -(-int(self.steps) // (self.num_envs * self.unroll)))


# -- the Q network ---------------------------------------------------------------------------------

def q_network(hidden) -> MLP:
    return MLP(tuple(hidden) + (1,))


def q_scaled(hidden, params, stats, obs, action):
    """Q / scale: the network's output, O(1)."""
    return q_network(hidden).apply(params, jnp.concatenate([normalize(stats, obs), action], -1))[..., 0]


def q_value(hidden, q, obs, action):
    """Q(s, a) in return units, for the pytree `train_sarsa` returns."""
    return q["scale"] * q_scaled(hidden, q["params"], q["stats"], obs, action)


def _clip_straight_through(a):
    return a + jax.lax.stop_gradient(jnp.clip(a, -1.0, 1.0) - a)


# -- the adversary -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class SarsaAdversary:
    """Plugs into `Game` as an adversary whose `params` come from `sarsa_state`."""

    protagonist: Protagonist
    obs_size: int
    action_size: int
    target: str
    """obs (a_bar_a = 0) or hybrid (a_bar_a chosen jointly)."""
    q_hidden: tuple
    steps: int
    step_size: float
    """Sign-gradient step, as a fraction of the box's half-width."""
    learned: bool = False
    restarts: int = 1
    """Random starts; the best iterate over all of them is kept."""
    threat: str = "multiplicative"
    """The observation threat model searched, which must be the `Game`'s: the paper's s (1 + kappa
    delta), or additive s + kappa sigma delta with sigma the victim's normaliser std."""

    def __post_init__(self):
        if self.target not in TARGETS:
            raise ValueError(f"SarsaAdversary target must be one of {TARGETS} (got {self.target!r})")
        if self.threat not in THREATS:
            raise ValueError(f"SarsaAdversary threat must be one of {THREATS} (got {self.threat!r})")
        if self.steps < 0 or self.restarts < 1:
            raise ValueError(f"an RS search needs steps >= 0 and restarts >= 1 (got {self.steps}, {self.restarts})")

    @classmethod
    def from_config(cls, protagonist: Protagonist, target: str, cfg: SarsaConfig,
                    threat: str = "multiplicative") -> SarsaAdversary:
        return cls(protagonist, protagonist.obs_size, protagonist.action_size, target, tuple(cfg.q_hidden),
                   cfg.attack_steps, cfg.attack_step_size, restarts=cfg.attack_restarts, threat=threat)

    def perceived(self, victim, obs, delta, kappa):
        """The victim's view of `obs` under delta, in this adversary's threat model."""
        if self.threat == "multiplicative":
            return perturb_observation(obs, delta, kappa)
        return obs + kappa * std(victim["stats"]) * jnp.clip(delta, -1.0, 1.0)

    def objective(self, params, obs):
        """-> f(delta_s, a_bar_a) = Q(s, clip(mu(s_tilde) + eta a_bar_a)) per state (to minimise)."""
        victim, q = params["victim"], params["q"]
        kappa, eta = params["kappa"], params["eta"]

        def f(delta_s, a_bar_a):
            x = normalize(victim["stats"], self.perceived(victim, obs, delta_s, kappa))
            mu = self.protagonist.mode(victim["params"], x)
            if self.target == "hybrid":
                mu = _clip_straight_through(mu + eta * a_bar_a)
            return q_value(self.q_hidden, q, obs, mu)

        return f

    def attack(self, params, obs, key):
        """-> (a_bar_s, a_bar_a, Q at them) for a batch [..., d_s] of true observations."""
        batch = obs.shape[:-1]
        r = max(1, int(self.restarts))
        flat = jnp.tile(obs.reshape((-1, self.obs_size)), (r, 1))  # [r * n, d_s], restart-major
        n = flat.shape[0]
        f = self.objective(params, flat)
        k_s, k_a = jax.random.split(key)
        d_s = jax.random.uniform(k_s, (n, self.obs_size), flat.dtype, -1.0, 1.0)
        d_a = (jax.random.uniform(k_a, (n, self.action_size), flat.dtype, -1.0, 1.0) if self.target == "hybrid"
               else jnp.zeros((n, self.action_size), flat.dtype))

        def keep(best, cur, value):
            bv, bs, ba = best
            better = value < bv
            return (jnp.where(better, value, bv), jnp.where(better[:, None], cur[0], bs),
                    jnp.where(better[:, None], cur[1], ba))

        def step(carry, _):
            cur, best = carry
            value, vjp = jax.vjp(f, *cur)
            g_s, g_a = vjp(jnp.ones_like(value))
            best = keep(best, cur, value)
            new_s = jnp.clip(cur[0] - self.step_size * jnp.sign(g_s), -1.0, 1.0)
            new_a = jnp.clip(cur[1] - self.step_size * jnp.sign(g_a), -1.0, 1.0) if self.target == "hybrid" \
                else cur[1]
            return ((new_s, new_a), best), None

        best0 = (jnp.full((n,), jnp.inf, flat.dtype), d_s, d_a)
        (cur, best), _ = jax.lax.scan(step, ((d_s, d_a), best0), None, length=self.steps)
        value, b_s, b_a = keep(best, cur, f(*cur))
        # The best restart per state.
        value = value.reshape((r, -1))
        pick = jnp.argmin(value, axis=0)
        take = lambda x: jnp.take_along_axis(x.reshape((r, -1) + x.shape[1:]),
                                             pick.reshape((1, -1) + (1,) * (x.ndim - 1)), axis=0)[0]
        b_s, b_a, value = take(b_s), take(b_a), take(value.reshape(-1))
        out = lambda x: jax.lax.stop_gradient(x.reshape(batch + x.shape[1:]))
        return out(b_s), out(b_a), out(value)

    def sample(self, params, obs, key):
        a_s, a_a, _ = self.attack(params, obs, key)
        return a_s, a_a, None, jnp.zeros(obs.shape[:-1], obs.dtype)

    def mode(self, params, obs, key=None):
        return self.sample(params, obs, jax.random.PRNGKey(0) if key is None else key)[:2]


def sarsa_state(q, victim_state: PlayerState, eta, kappa) -> PlayerState:
    """An RS attacker's 'parameters' for `Game`: its Q, the victim it differentiates through, the
    budgets. Its stats are the identity normaliser (count 0), so that `Game.perturbation` hands the
    attack the true observations, as for `evaluation.whitebox_state`."""
    obs_size = victim_state.stats.mean.shape[-1]
    params = {"q": q, "victim": {"params": victim_state.params, "stats": victim_state.stats},
              "eta": jnp.asarray(eta, jnp.float32), "kappa": jnp.asarray(kappa, jnp.float32)}
    return PlayerState(params=params, opt_state=None, stats=init_stats(obs_size))


# -- learning Q ------------------------------------------------------------------------------------------

def make_sarsa_trainer(env: TaskEnv, protagonist_net: Protagonist, cfg: SarsaConfig, discount: float):
    """-> fn(victim_state, key) -> (q, diagnostics): traceable (jit it, or vmap it over seeds)."""
    if cfg.victim_action not in ("sample", "mean"):
        raise ValueError(f"SarsaConfig.victim_action must be 'sample' or 'mean' (got {cfg.victim_action!r})")
    gamma = float(cfg.discount if cfg.discount is not None else discount)
    n_env, length, iterations = int(cfg.num_envs), int(cfg.unroll), cfg.iterations
    n = n_env * length
    if n % cfg.minibatches:
        raise ValueError(f"num_envs * unroll ({n}) must be a multiple of minibatches ({cfg.minibatches})")
    horizon = min(1.0 / max(1.0 - gamma, 1e-6), float(env.episode_steps))
    hidden = tuple(cfg.q_hidden)
    net = q_network(hidden)
    d_s, d_a = env.obs_size, env.action_size
    total = iterations * cfg.epochs * cfg.minibatches  # Adam steps
    decay_from = (2 * iterations // 3) * cfg.epochs * cfg.minibatches

    def lr(count):  # constant, then linearly down to 0 over the last third (SA_PPO's schedule)
        return cfg.lr * jnp.clip((total - count) / max(total - decay_from, 1), 0.0, 1.0)

    opt = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(lr))
    v_step = jax.vmap(env.step)

    def act(victim, obs, key):
        x = normalize(victim.stats, obs)
        if cfg.victim_action == "mean":
            return protagonist_net.mode(victim.params, x)
        return protagonist_net.sample(victim.params, x, key)[0]

    def rollout(victim, env_state, pool, key):
        def step(state, k):
            action = act(victim, state.obs, k)
            nxt, reward, term, trunc = v_step(state, action)
            done = jnp.maximum(term, trunc)
            finite = jnp.all(jnp.isfinite(nxt.obs), axis=-1)
            out = {"obs": state.obs, "action": action, "reward": reward, "termination": term, "done": done,
                   "final_obs": jnp.where(finite[:, None], nxt.obs, 0.0), "ep_return": nxt.ep_return * done}
            return select(done, pool, nxt), out

        return jax.lax.scan(step, env_state, jax.random.split(key, length))

    def regulariser(params, stats, obs, action, key, eps):
        """mean((Q(s, a + d*) - Q(s, a))^2) / scale^2, d* by PGD in the eps ball (held fixed)."""
        q0 = q_scaled(hidden, params, stats, obs, action)
        gap = lambda p, d: q_scaled(hidden, p, stats, obs, jnp.clip(action + d, -1.0, 1.0)) - q0
        d = eps * jax.random.uniform(key, action.shape, action.dtype, -1.0, 1.0)
        sg = jax.lax.stop_gradient(params)
        for _ in range(cfg.reg_steps):
            g = jax.grad(lambda d: jnp.sum(gap(sg, d) ** 2))(d)
            d = jnp.clip(d + 0.5 * eps * jnp.sign(g), -eps, eps)
        return jnp.mean(gap(params, jax.lax.stop_gradient(d)) ** 2)

    def loss_fn(params, stats, batch, key, eps):
        td = jnp.mean((q_scaled(hidden, params, stats, batch["obs"], batch["action"]) - batch["target"]) ** 2)
        if cfg.reg <= 0 or cfg.reg_eps <= 0:
            return td, (td, jnp.zeros_like(td))
        reg = jnp.where(eps > 0, regulariser(params, stats, batch["obs"], batch["action"], key, eps), 0.0)
        return td + cfg.reg * reg, (td, reg)

    grad_fn = jax.grad(loss_fn, has_aux=True)

    def iteration(carry, i):
        params, opt_state, stats, scale, env_state, pool, victim, key, last_return = carry
        key, k_roll, k_boot, k_fit = jax.random.split(key, 4)
        env_state, traj = rollout(victim, env_state, pool, k_roll)
        stats = update_stats(stats, traj["obs"])
        r_scale = jnp.maximum(jnp.mean(jnp.abs(traj["reward"])), 1e-3) * horizon
        scale = jnp.where(i == 0, r_scale, scale)
        qs = lambda o, a: q_scaled(hidden, params, stats, o, a)
        k_f, k_b = jax.random.split(k_boot)
        q_sa = qs(traj["obs"], traj["action"])
        q_final = qs(traj["final_obs"], act(victim, traj["final_obs"], k_f))
        q_boot = qs(env_state.obs, act(victim, env_state.obs, k_b))
        # SARSA: the next state's Q at the action taken there; at an episode end the true final
        # state's, at a fresh action (a time limit bootstraps from it, a termination drops it).
        q_next = jnp.where(traj["done"] > 0, q_final, jnp.concatenate([q_sa[1:], q_boot[None]], 0))
        rewards = traj["reward"] / scale
        _, target = compute_gae(rewards, q_sa, q_next, traj["termination"], traj["done"], gamma, cfg.td_lambda)
        bellman = rewards + gamma * (1.0 - traj["termination"]) * q_next - q_sa
        data = {"obs": traj["obs"].reshape(n, d_s), "action": traj["action"].reshape(n, d_a),
                "target": jax.lax.stop_gradient(target).reshape(n)}
        progress = i / max(iterations, 1)
        eps = cfg.reg_eps * jnp.clip(3.0 * progress - 1.0, 0.0, 1.0)

        def epoch(c, k):
            k_perm, k_reg = jax.random.split(k)
            perm = jax.random.permutation(k_perm, n)
            mbs = jax.tree_util.tree_map(lambda x: x[perm].reshape((cfg.minibatches, -1) + x.shape[1:]), data)

            def minibatch(c, xs):
                p, o = c
                mb, kk = xs
                grads, aux = grad_fn(p, stats, mb, kk, eps)
                updates, o = opt.update(grads, o, p)
                return (optax.apply_updates(p, updates), o), aux

            return jax.lax.scan(minibatch, c, (mbs, jax.random.split(k_reg, cfg.minibatches)))

        (params, opt_state), (td, reg) = jax.lax.scan(epoch, (params, opt_state),
                                                      jax.random.split(k_fit, cfg.epochs))
        episodes = traj["done"].sum()
        last_return = jnp.where(episodes > 0, traj["ep_return"].sum() / jnp.maximum(episodes, 1.0), last_return)
        resid = target - q_sa
        diag = {"td_loss": jnp.mean(td), "reg_loss": jnp.mean(reg), "eps": eps,
                "target_loss_before": jnp.mean(resid**2),
                "explained_variance": 1.0 - jnp.var(resid) / jnp.maximum(jnp.var(target), 1e-12),
                "bellman_error": jnp.mean(bellman**2), "q_mean": scale * jnp.mean(q_sa),
                "train_return": last_return}
        return (params, opt_state, stats, scale, env_state, pool, victim, key, last_return), diag

    def train(victim_state: PlayerState, key):
        k_init, k_env, key = jax.random.split(key, 3)
        params = net.init(k_init, jnp.zeros((d_s + d_a,)))
        resets = jax.vmap(env.reset)(jax.random.split(k_env, 2 * n_env))  # one call site for both
        env_state = jax.tree_util.tree_map(lambda x: x[:n_env], resets)
        pool = jax.tree_util.tree_map(lambda x: x[n_env:], resets)
        victim = PlayerState(params=victim_state.params, opt_state=None, stats=victim_state.stats)
        carry = (params, opt.init(params), init_stats(d_s), jnp.ones((), jnp.float32), env_state, pool, victim, key,
                 jnp.full((), jnp.nan, jnp.float32))
        carry, diag = jax.lax.scan(iteration, carry, jnp.arange(iterations))
        params, _, stats, scale = carry[:4]
        return {"params": params, "stats": stats, "scale": scale}, diag

    return train


def train_sarsa(env: TaskEnv, protagonist_net: Protagonist, victim_state: PlayerState, key, cfg: SarsaConfig,
                discount: float):
    """Learn the victim's Q. -> (q: {'params', 'stats', 'scale'}, diagnostics: per-iteration arrays,
    'td_loss' the curve of the fitted (scaled) TD loss, 'bellman_error' the one-step TD residual,
    'explained_variance' of the SARSA(lambda) targets by Q before each fit, 'q_mean', 'train_return')."""
    fn = make_sarsa_trainer(env, protagonist_net, cfg, discount)
    return jax.jit(fn)(victim_state, key)
