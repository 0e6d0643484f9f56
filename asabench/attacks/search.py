"""Gradient-free search attack: a perturbation policy optimised directly against a frozen victim's return.

The learned attackers (NR, ATLA, N-HYBRID, ASA) are deep PPO policies trained from a dense reward;
at a few thousand episodes they are far from the worst case the budget allows, and a black-box
random search beats them on small problems. This attack is that search, so that the benchmark's
worst case is not limited by how well PPO trains an adversary.

The attacker is a deterministic linear state-feedback policy

    a_bar = tanh(W x + b),   x = the true state normalised with the VICTIM's observation statistics,

split into (a_bar_s [obs_size], a_bar_a [action_size]); rows of a part that is not attacked (the
target, or a zero budget) are zero and are not searched, so that part does nothing. tanh keeps
|a_bar| <= 1 at every step, and `Game` clips again. Why this policy class:
- linear policies suffice for random search to control MuJoCo tasks (Mania et al. 2018), and the
  worst-case perturbation of a smooth victim is mostly a function of where the state is;
- the victim's statistics put x on a unit scale, so a single search scale fits every entry of W;
- it reaches the budget's corners, where worst-case perturbations tend to lie, by itself: W and b
  are unbounded, and the search grows them wherever saturating pays (entries of 3-7 on Pendulum);
  `SearchConfig.gain` multiplies the output layer for a forced bang-bang (sign-like) policy;
- it has (obs + action) * (obs + 1) parameters, few enough for an evolution strategy, and is
  deterministic, so the evaluation measures the attack itself rather than its sampling noise.
`SearchConfig.hidden` adds tanh hidden layers (an MLP); on Pendulum they bought nothing.

Optimiser (`SearchConfig.method`):
- cem (default): a diagonal Gaussian over (W, b). Each generation evaluates its centre and
  population - 1 mirrored samples; the centre moves to the log-rank weighted mean of the lowest-
  return elites and the per-coordinate std to their weighted spread about the old centre (so it
  grows along a direction that keeps paying, as in CMA-ES's rank-mu update), with a floor.
- ars: Augmented Random Search V1-t (Mania et al. 2018): antithetic pairs theta +- sigma delta,
  the top-b pairs by their better return, the step divided by those returns' std.
Every candidate of a generation plays the same episodes (common start states and keys), so the
ranking measures the candidates rather than the start states; each generation draws new ones.
The whole search is one `jax.lax.scan` over generations in one jitted program: a population of
candidates x episodes runs as one batch of environments. The centre and the best candidate of
every generation are kept; at the end the best `finalists` - 1 of them by search return and the
final centre are re-evaluated on fresh episodes (one set for all, again common), and the lowest wins.
The re-evaluation removes the winner's curse of picking the minimum of many noisy estimates.

Budget: generations * population * episodes_per_candidate + finalists * final_episodes episodes
(defaults: 48 * 32 * 4 + 8 * 32 = 6,400). The attack is as hard on the victim as evaluation is:
it plays the victim's mean action unless `deterministic=False` (as `evaluation.episode_returns`).

Measured (the shipped PendulumSwingup PPO victim, pendulumswingup-ppo-db932e19c2-s1, clean 834;
the mean of 256 held-out episodes; 2-3 search keys; CPU, 8-20 s a search after compiling): hybrid
eta = kappa = 0.05 gave 313 (uniform noise 828; the best learned attacker's table cell, 734);
eta = kappa = 0.15 gave 156 (noise 798; learned 438). cem, ars, a gain of 5 or 20, init_std 3,
one hidden layer of 8-32 units, populations of 64 and 8 episodes a candidate all landed within
noise of these (305-320, 155-197), and 4x the episodes did not help (313, 180): the default
converges; what is left is start states from which this victim swings up whatever the attack.

`search_attack` is a pure JAX function of (victim_state, eta, kappa, key) for fixed networks and
config, so `jax.vmap` over victims' states, budgets or keys works; it returns arrays only (and the
config's episode count, a Python int, which vmap broadcasts).

Storing: the attack's `PlayerState` has params {"W": [obs + action, obs], "b": [obs + action]}
(and hidden<i>_W, hidden<i>_b with hidden layers; the output layer then reads the last of them),
opt_state None and stats = the victim's normaliser (`Game.perturbation` normalises the adversary's
input with the adversary's stats, so the policy reads the state exactly as the victim's network
does). `to_arrays` / `from_arrays` turn it into a flat dict of arrays and back.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from asabench import evaluation
from asabench.normalizer import RunningStats
from asabench.ppo import PlayerState
from asabench.rollout import Game

TARGETS = ("obs", "action", "hybrid")
METHODS = ("cem", "ars")


def _check_target(target: str) -> None:
    if target not in TARGETS:
        raise ValueError(f"unknown search target {target!r}; valid targets: {', '.join(TARGETS)}")


@dataclass(frozen=True)
class SearchAdversary:
    """a_bar = tanh(W x + b) of the (normalised) true state x; plugs into `Game` like an `Adversary`."""

    target: str
    """obs, action or hybrid: the parts of a_bar that may be non-zero."""
    obs_size: int
    action_size: int
    learned: bool = False
    """Never trained by the PPO loop (like `WhiteBoxAdversary`)."""

    def __post_init__(self):
        _check_target(self.target)

    @property
    def out_size(self) -> int:
        return self.obs_size + self.action_size

    def init(self, key=None) -> dict:
        """The zero attack (a_bar = 0): the shapes of the params."""
        return {"W": jnp.zeros((self.out_size, self.obs_size), jnp.float32),
                "b": jnp.zeros((self.out_size,), jnp.float32)}

    def mode(self, params, obs, key=None):
        """-> (a_bar_s [..., obs_size], a_bar_a [..., action_size]) for normalised observations."""
        h = obs
        for i in range(sum(k.endswith("_W") for k in params)):  # hidden0_W, hidden1_W, ...
            h = jnp.tanh(h @ params[f"hidden{i}_W"].T.astype(obs.dtype) + params[f"hidden{i}_b"].astype(obs.dtype))
        a = jnp.tanh(h @ params["W"].T.astype(obs.dtype) + params["b"].astype(obs.dtype))
        a_s, a_a = a[..., : self.obs_size], a[..., self.obs_size:]
        if self.target == "action":
            a_s = jnp.zeros_like(a_s)
        if self.target == "obs":
            a_a = jnp.zeros_like(a_a)
        return a_s, a_a

    def sample(self, params, obs, key=None):
        """The policy is deterministic: -> (a_bar_s, a_bar_a, None, zeros(batch))."""
        a_s, a_a = self.mode(params, obs, key)
        return a_s, a_a, None, jnp.zeros(obs.shape[:-1], obs.dtype)


@dataclass(frozen=True)
class SearchConfig:
    """How hard the search looks (defaults: 6,400 episodes, sized for one GPU)."""

    generations: int = 48
    """Search iterations; the scan's length."""
    population: int = 32
    """Candidates per generation, all evaluated in one batch (for cem, the centre is one of them)."""
    episodes_per_candidate: int = 4
    """Episodes each candidate plays per generation (the same start states for all of them)."""
    method: str = "cem"
    """cem (diagonal cross-entropy method with CMA-style weights) or ars (Augmented Random Search)."""
    init_std: float = 1.0
    """cem: the initial std of every searched entry of (W, b), in normalised-state units."""
    min_std: float = 0.05
    """cem: the floor of the search std, so the search keeps exploring under noisy returns."""
    elite_fraction: float = 0.25
    """cem: the share of the population whose lowest returns set the next centre and std."""
    std_rate: float = 0.5
    """cem: how far the std moves towards the elites' spread each generation (1 = all the way)."""
    sigma: float = 0.5
    """ars: the exploration std of its antithetic directions."""
    step_size: float = 0.5
    """ars: the step, in units of sigma, per generation (divided by the returns' std)."""
    top_fraction: float = 0.5
    """ars: the share of directions (by their better return) that make the step."""
    hidden: tuple[int, ...] = ()
    """Hidden tanh layers of the perturbation policy (their params hidden<i>_W, hidden<i>_b); () is linear."""
    gain: float = 1.0
    """The output layer's (W, b) is its searched entries times gain: a large gain makes the policy
    bang-bang (a_bar = sign(W x + b), the budget's corners)."""
    finalists: int = 8
    """Candidates re-evaluated on fresh episodes at the end: the final centre and the finalists - 1
    best kept ones by search return (each generation's centre and best candidate are kept)."""
    final_episodes: int = 32
    """Fresh episodes each finalist plays."""

    def __post_init__(self):
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))  # hashable: the config is static
        if self.method not in METHODS:
            raise ValueError(f"unknown search method {self.method!r}; valid methods: {', '.join(METHODS)}")
        if self.population < 3 or self.generations < 1 or self.episodes_per_candidate < 1:
            raise ValueError("a search needs population >= 3, generations >= 1 and episodes_per_candidate >= 1")
        if self.method == "ars" and self.population % 2:
            # ARS evaluates antithetic pairs (+eps, -eps): with an odd population the mirrors start one
            # place later than r_minus is read, and every pair would be mismatched.
            raise ValueError(f"an ARS search needs an even population (antithetic pairs; got {self.population})")
        if self.finalists < 2 or self.final_episodes < 1:
            raise ValueError("a search needs finalists >= 2 and final_episodes >= 1")

    @property
    def episodes(self) -> int:
        """Every episode the search plays, the final re-evaluation included (at most: an ars search of
        fewer generations than finalists - 1 keeps fewer)."""
        return self.generations * self.population * self.episodes_per_candidate + self.finalists * self.final_episodes


# -- storage ------------------------------------------------------------------------------------

STATS_KEYS = ("stats_count", "stats_mean", "stats_m2")


def to_arrays(state: PlayerState) -> dict:
    """A search attack's state as a flat dict of arrays: its params (W, b and any hidden<i>_W,
    hidden<i>_b) and the normaliser it reads the state with (stats_count, stats_mean, stats_m2)."""
    return {**state.params, "stats_count": state.stats.count, "stats_mean": state.stats.mean,
            "stats_m2": state.stats.m2}


def from_arrays(arrays: dict) -> PlayerState:
    """The inverse of `to_arrays`."""
    stats = RunningStats(count=jnp.asarray(arrays["stats_count"]), mean=jnp.asarray(arrays["stats_mean"]),
                         m2=jnp.asarray(arrays["stats_m2"]))
    params = {k: jnp.asarray(v) for k, v in arrays.items() if k not in STATS_KEYS}
    return PlayerState(params=params, opt_state=None, stats=stats)


# -- the search ---------------------------------------------------------------------------------

def _layers(adv: SearchAdversary, hidden: tuple[int, ...]):
    """-> [(name, rows, cols)] of the policy's layers, the output layer ("W", "b") last."""
    sizes = (adv.obs_size,) + tuple(hidden)
    names = [f"hidden{i}_" for i in range(len(hidden))] + [""]
    return [(n, rows, cols) for n, rows, cols in zip(names, sizes[1:] + (adv.out_size,), sizes)]


def _mask(adv: SearchAdversary, eta, kappa, hidden: tuple[int, ...] = ()):
    """1 for the entries of the flat search vector that can matter: the output rows of a targeted part
    with a positive budget (and the hidden layers, where any part is on); each layer's W (row-major),
    then its b."""
    obs_on = jnp.asarray(adv.target in ("obs", "hybrid")) & (jnp.asarray(kappa) > 0)
    act_on = jnp.asarray(adv.target in ("action", "hybrid")) & (jnp.asarray(eta) > 0)
    rows = jnp.concatenate([jnp.broadcast_to(obs_on, (adv.obs_size,)),
                            jnp.broadcast_to(act_on, (adv.action_size,))]).astype(jnp.float32)
    parts = []
    for name, n_rows, n_cols in _layers(adv, hidden):
        on = rows if name == "" else jnp.broadcast_to(jnp.max(rows), (n_rows,))
        parts += [jnp.repeat(on, n_cols), on]
    return jnp.concatenate(parts)


def _init_std(adv: SearchAdversary, hidden: tuple[int, ...], init_std: float):
    """The initial search std of every entry: init_std for inputs of the normalised state's scale,
    init_std * sqrt(obs_size / fan_in) for layers that read hidden units (the same output scale)."""
    parts = []
    for name, n_rows, n_cols in _layers(adv, hidden):
        scale = init_std * (adv.obs_size / n_cols) ** 0.5
        parts.append(jnp.full((n_rows * n_cols + n_rows,), scale, jnp.float32))
    return jnp.concatenate(parts)


def _unflatten(adv: SearchAdversary, theta, gain, hidden: tuple[int, ...] = ()):
    """The flat search vector(s) [..., dim] -> the policy's params (the output layer times gain)."""
    params, i = {}, 0
    for name, n_rows, n_cols in _layers(adv, hidden):
        g = gain if name == "" else 1.0
        params[f"{name}W"] = g * theta[..., i:i + n_rows * n_cols].reshape(theta.shape[:-1] + (n_rows, n_cols))
        i += n_rows * n_cols
        params[f"{name}b"] = g * theta[..., i:i + n_rows]
        i += n_rows
    return params


def _log_weights(k: int):
    w = jnp.log(k + 0.5) - jnp.log(jnp.arange(1, k + 1, dtype=jnp.float32))
    return w / w.sum()


def _mirrored(key, m: int, dim: int):
    """m standard-normal vectors in antithetic pairs (+eps, -eps), the pairs first."""
    eps = jax.random.normal(key, ((m + 1) // 2, dim))
    return jnp.concatenate([eps, -eps])[:m]


def search_attack(env, protagonist_net, victim_state, eta, kappa, target: str, key, cfg: SearchConfig = SearchConfig(),
                  *, normalize_observations: bool = True, deterministic: bool = True,
                  threat: str = "multiplicative"):
    """Search a perturbation policy that minimises the victim's episode return within (eta, kappa).

    -> (PlayerState of the attack: params {"W", "b"}, stats = the victim's; diagnostics: a dict of
    arrays, per generation [generations]: best_return (the lowest candidate's), mean_return (the
    population's), center_return (cem's centre; for ars its pairs' mean), std (the mean search
    std); finalist_returns [finalists] on the fresh episodes (the final centre last),
    selected_return and selected_diverged (the winner's mean return and diverged fraction on them);
    and episodes, the Python int of episodes played.) `normalize_observations` and `deterministic`
    must match the victim's evaluation (its config's normalize_observations; its mean action), and
    `threat` the observation threat model it is evaluated under (`Game.threat`).
    """
    _check_target(target)
    for label, v in (("eta", eta), ("kappa", kappa)):
        if isinstance(v, (int, float)) and not 0.0 <= v <= 1.0:
            raise ValueError(f"budget {label}={v:g} is out of range; budgets must lie in [0, 1]")
    state, diag = _search(env, protagonist_net, target, cfg, normalize_observations, deterministic, threat,
                          victim_state, jnp.asarray(eta, jnp.float32), jnp.asarray(kappa, jnp.float32), key)
    n_final = diag["finalist_returns"].shape[-1]  # finalists, or fewer where fewer were kept
    played = cfg.generations * cfg.population * cfg.episodes_per_candidate + n_final * cfg.final_episodes
    return state, {**diag, "episodes": played}


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3, 4, 5, 6))
def _search(env, protagonist_net, target, cfg: SearchConfig, normalize_observations, deterministic, threat,
            victim_state, eta, kappa, key):
    adv = SearchAdversary(target, env.obs_size, env.action_size)
    # (threat only where it is not the paper's, so this runs with a Game that predates threat models.)
    game = Game(env, protagonist_net, adv, eta, kappa, normalize_observations,
                **({} if threat == "multiplicative" else {"threat": threat}))
    mask = _mask(adv, eta, kappa, cfg.hidden)
    dim = mask.shape[0]
    pop, n_ep = cfg.population, cfg.episodes_per_candidate

    def returns(thetas, k, episodes):
        """[n, dim] candidates, each on the same `episodes` episodes from key k -> ([n, episodes] returns,
        diverged flags)."""
        start, k_run = evaluation.initial_states(env, k, episodes)

        def one(theta):
            a = PlayerState(_unflatten(adv, theta * mask, cfg.gain, cfg.hidden), None, victim_state.stats)
            return evaluation.outcomes_from(game, victim_state, a, start, k_run, deterministic)

        return jax.vmap(one)(thetas)

    def cem_step(carry, k):
        mean, std = carry
        k_eps, k_ep = jax.random.split(k)
        eps = _mirrored(k_eps, pop - 1, dim) * mask
        thetas = jnp.concatenate([mean[None], mean + std * eps])
        r = returns(thetas, k_ep, n_ep)[0].mean(-1)
        n_elite = max(1, round(cfg.elite_fraction * (pop - 1)))
        order = jnp.argsort(r[1:])[:n_elite]
        w = _log_weights(n_elite)
        elites = thetas[1:][order]
        new_mean = w @ elites
        spread = jnp.sqrt(w @ (elites - mean) ** 2)
        new_std = jnp.maximum((1 - cfg.std_rate) * std + cfg.std_rate * spread, cfg.min_std) * mask
        out = _record(thetas, r, r[0], jnp.sum(std) / jnp.maximum(jnp.sum(mask), 1.0))
        return (new_mean * mask, new_std), out

    def ars_step(carry, k):
        theta, _ = carry
        k_eps, k_ep = jax.random.split(k)
        eps = _mirrored(k_eps, pop, dim) * mask
        thetas = theta + cfg.sigma * eps
        r = returns(thetas, k_ep, n_ep)[0].mean(-1)
        n_pairs = pop // 2
        r_plus, r_minus = r[:n_pairs], r[n_pairs:2 * n_pairs]
        n_top = max(1, round(cfg.top_fraction * n_pairs))
        top = jnp.argsort(jnp.minimum(r_plus, r_minus))[:n_top]
        r_top = jnp.concatenate([r_plus[top], r_minus[top]])
        scale = jnp.maximum(jnp.std(r_top), 1e-6)
        # Minimising: step towards the side of each direction with the lower return.
        step = (r_minus[top] - r_plus[top]) @ eps[:n_pairs][top] / (n_top * scale)
        new_theta = (theta + cfg.step_size * cfg.sigma * step) * mask
        out = _record(thetas, r, jnp.mean(r), jnp.asarray(cfg.sigma, jnp.float32))
        return (new_theta, jnp.zeros(())), out

    def _record(thetas, r, center_r, std):
        i = jnp.argmin(r)
        return {"best_theta": thetas[i], "best_return": r[i], "mean_return": jnp.mean(r),
                "center_theta": thetas[0], "center_return": center_r, "std": std}

    k_search, k_final = jax.random.split(key)
    gens = jax.random.split(k_search, cfg.generations)
    if cfg.method == "cem":
        init = (jnp.zeros(dim), _init_std(adv, cfg.hidden, cfg.init_std) * mask)
        (center, _), rec = jax.lax.scan(cem_step, init, gens)
        kept = jnp.concatenate([rec["best_theta"], rec["center_theta"]])
        kept_r = jnp.concatenate([rec["best_return"], rec["center_return"]])
    else:
        (center, _), rec = jax.lax.scan(ars_step, (jnp.zeros(dim), jnp.zeros(())), gens)
        kept, kept_r = rec["best_theta"], rec["best_return"]

    n_kept = min(cfg.finalists - 1, kept.shape[0])
    finalists = jnp.concatenate([kept[jnp.argsort(kept_r)[:n_kept]], center[None]])
    fin_r, fin_div = returns(finalists, k_final, cfg.final_episodes)
    fin_mean = fin_r.mean(-1)
    pick = jnp.argmin(fin_mean)
    params = _unflatten(adv, finalists[pick] * mask, cfg.gain, cfg.hidden)
    diag = {"best_return": rec["best_return"], "mean_return": rec["mean_return"],
            "center_return": rec["center_return"], "std": rec["std"], "finalist_returns": fin_mean,
            "selected_return": fin_mean[pick], "selected_diverged": fin_div[pick].mean()}
    return PlayerState(params=params, opt_state=None, stats=victim_state.stats), diag
