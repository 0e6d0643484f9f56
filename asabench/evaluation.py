"""Batched evaluation: every episode of an evaluation runs in parallel, all cells of a grid at once.

Episodes start from fresh resets and run the full length with no auto-reset; the return is the
sum of true rewards until the episode ends. The protagonist acts with its mean action unless
`deterministic=False`; an attacker samples from its policy (a random attacker must), unless a
cell's `attacker_mode` is 'mean' (a learned attacker's mean perturbation, `MeanAdversary`).
Every program is traced at its protagonist run's matmul precision (`GridKey.precision`).
A grid runs as two compiled programs, the resets and then the rollouts, so that every attack
kind of a task shares the reset and the programs compile side by side (`grid_executables`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from asabench.normalizer import init_stats
from asabench.perturbation import check_threat, perturb_action
from asabench.ppo import PlayerState
from asabench.rollout import Game


def evaluation_action(game: Game, prot, adv, obs, key, deterministic: bool = True):
    """The action that reaches the environment in an evaluation step: the adversary perturbs the
    observation, the protagonist acts on it (its mean action if `deterministic`), the adversary
    perturbs the action. Both backends step with it (dm_control's outside JAX). The observation is
    perturbed under the game's threat model (`Game.perceive`)."""
    k_a, k_p = jax.random.split(key)
    a_s, a_a, _, _ = game.perturbation(adv, obs, k_a)
    x = game.protagonist_input(prot, game.perceive(prot, obs, a_s))
    if deterministic:
        action = game.protagonist.mode(prot.params, x)
    else:
        action = game.protagonist.sample(prot.params, x, k_p)[0]
    return perturb_action(action, a_a, game.eta)


def whitebox_state(prot, kappa, obs_size: int):
    """A white-box attacker's 'parameters': the victim it differentiates through, and its budget."""
    return PlayerState(params={"victim": {"params": prot.params, "stats": prot.stats}, "kappa": kappa},
                       opt_state=None, stats=init_stats(obs_size))


def initial_states(env, key, num_episodes: int):
    """-> (reset states of `num_episodes` episodes, the key their rollout draws from).

    How `key` is split is part of the stored results: common random numbers give every attack on
    a run the same initial states (`_key_for`), and the dm_control backend replays these keys."""
    keys = jax.random.split(key, num_episodes + 1)
    return jax.vmap(env.reset)(keys[1:]), keys[0]


def outcomes_from(game: Game, prot, adv, state, key, deterministic: bool = True):
    """Run episodes from their reset `state` (batched) to the end. -> (returns, diverged flags).

    A diverged episode (its simulation turned NaN; TaskEnv ends it there, unpaid) keeps what it
    earned before, which is a return the policy did not finish: its flag says so."""
    num_episodes = state.obs.shape[0]
    v_step = jax.vmap(game.env.step)

    def step(carry, k):
        state, total, alive, diverged = carry
        nxt, reward, term, trunc = v_step(state, evaluation_action(game, prot, adv, state.obs, k, deterministic))
        total = total + jnp.where(alive > 0, reward, 0.0)
        diverged = diverged | ((alive > 0) & ~jnp.all(jnp.isfinite(nxt.obs), axis=-1))
        alive = alive * (1.0 - jnp.maximum(term, trunc))
        return (nxt, total, alive, diverged), None

    init = (state, jnp.zeros(num_episodes), jnp.ones(num_episodes), jnp.zeros(num_episodes, bool))
    (_, total, _, diverged), _ = jax.lax.scan(step, init, jax.random.split(key, game.env.episode_steps))
    return total, diverged


def episode_outcomes(game: Game, prot, adv, key, num_episodes: int, deterministic: bool = True):
    """-> ([num_episodes] returns, [num_episodes] diverged flags), from fresh resets drawn from
    `key`. Traceable: callers jit and vmap it. The grid below runs the same two steps as two
    programs (`initial_states`, then `outcomes_from`)."""
    state, key = initial_states(game.env, key, num_episodes)
    return outcomes_from(game, prot, adv, state, key, deterministic)


def episode_returns(game: Game, prot, adv, key, num_episodes: int, deterministic: bool = True):
    """-> [num_episodes] returns (see `episode_outcomes`)."""
    return episode_outcomes(game, prot, adv, key, num_episodes, deterministic)[0]


# -- grids of evaluation cells ------------------------------------------------------------------

import contextlib  # noqa: E402
import functools  # noqa: E402
import hashlib  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, replace  # noqa: E402
from typing import NamedTuple  # noqa: E402

import numpy as np  # noqa: E402

from asabench import interrupt, provenance, tasks  # noqa: E402
from asabench.attacks import (ATTACKER_MODES, OPTIMISED, WHITEBOX_PGD, AttackError, check_budgets,  # noqa: E402
                              get_attack)
from asabench.perturbation import THREAT_MODELS  # noqa: E402
from asabench.attacks.whitebox import WhiteBoxAdversary  # noqa: E402
from asabench.envs import TaskEnv  # noqa: E402
from asabench.methods import get_method  # noqa: E402
from asabench.networks import Adversary, Protagonist  # noqa: E402

MASS_RANGE = (0.25, 2.0)


class GridKey(NamedTuple):
    """What the programs of a group of cells depend on: cells with one key share its programs."""

    task: str
    impl: str
    action_repeat: int
    episode_length: int
    protagonist: Protagonist
    adversary: object  # an Adversary or a WhiteBoxAdversary network
    episodes: int
    deterministic: bool
    threat: str = "multiplicative"
    """The observation threat model (`perturbation.THREAT_MODELS`); the default is the programs' of old."""
    precision: str | None = None
    """The matmul precision the programs are traced at (the protagonist run's `matmul_precision`);
    None: whatever scope the caller is in. Part of the key, so that one process never reuses a
    program compiled at another precision."""

    def _scoped(self, args: tuple) -> tuple:
        # the precision only where set: a key without one names the programs of old
        return args if self.precision is None else args + (self.precision,)

    def reset(self) -> tuple:
        """What the reset program depends on: all attack kinds of a task share it."""
        return self._scoped((self.task, self.impl, self.action_repeat, self.episode_length, self.episodes))

    def rollout(self) -> tuple:
        """What the rollout program depends on (the episode count comes with the reset's state)."""
        return self._scoped((self.task, self.impl, self.action_repeat, self.episode_length, self.protagonist,
                             self.adversary, self.deterministic, self.threat))


@dataclass(frozen=True)
class EvalCell:
    """One evaluation: a protagonist run under one attack, budget and model change."""

    run_id: str
    attack: str = "none"
    eta: float = 0.0
    kappa: float = 0.0
    attacker: str | None = None
    """Attacker run id (learned attacks)."""
    mass_scale: float = 1.0
    damping_scale: float = 1.0
    episodes: int = 20
    deterministic: bool = True
    backend: str = "mjx"
    threat: str = "multiplicative"
    """The observation threat model (`perturbation.THREAT_MODELS`)."""
    attacker_mode: str = "sample"
    """How a learned (or co-trained) attacker acts: 'sample' from its policy (the paper's
    protocol), or its 'mean' action (deterministic)."""
    artifact: str | None = None
    """For attacks optimised per victim (sarsa, search): the name of the stored artefact
    (`portfolio.artifact_name`), which says under which settings it was optimised."""

    def spec(self) -> dict:
        """The cell as an evaluation spec; fields added later are left out at their defaults, so
        that the ids of evaluations stored before them stay what they were."""
        from asabench.registry import EVAL_OMITTED_AT

        return {k: getattr(self, k) for k in self.__dataclass_fields__
                if not (k in EVAL_OMITTED_AT and getattr(self, k) == EVAL_OMITTED_AT[k])}


@contextlib.contextmanager
def scaled_model(env: TaskEnv, mass_scale, damping_scale):
    """Trace the environment with body masses (and inertias) and joint damping scaled.

    Playground steps `self._mjx_model`; swapping it while tracing makes the scales program
    inputs (Playground's own domain-randomisation wrapper does the same).
    """
    raw = env.env.unwrapped
    base = raw._mjx_model
    raw._mjx_model = base.replace(body_mass=base.body_mass * mass_scale,
                                  body_inertia=base.body_inertia * mass_scale,
                                  dof_damping=base.dof_damping * damping_scale)
    try:
        yield
    finally:
        raw._mjx_model = base


@functools.lru_cache(maxsize=16)
def _grid_env(task: str, impl: str, action_repeat: int, episode_length: int) -> TaskEnv:
    return TaskEnv(tasks.load_env(task, impl), action_repeat, episode_length)


def _at_precision(name: str | None):
    """The scope a program is traced in: `name` (precision.scoped), or the caller's where None."""
    from asabench import precision

    return contextlib.nullcontext() if name is None else precision.scoped(name)


@functools.lru_cache(maxsize=16)
def _reset_program(task: str, impl: str, action_repeat: int, episode_length: int, num_episodes: int,
                   precision: str | None = None):
    """jit(vmap over cells) of `initial_states` under each cell's model scales.

    A program of its own, not part of the rollout's: every attack kind of a task shares it, so a
    grid of several kinds compiles the reset once (CheetahRun's, which lets the body settle for
    200 physics steps, took 32 s of a GPU compile), and it compiles beside the rollouts."""
    env = _grid_env(task, impl, action_repeat, episode_length)

    def cell(mass, damping, key):
        with _at_precision(precision), scaled_model(env, mass, damping):
            return initial_states(env, key, num_episodes)

    return jax.jit(jax.vmap(cell))


@functools.lru_cache(maxsize=64)
def _rollout_program(task: str, impl: str, action_repeat: int, episode_length: int, protagonist: Protagonist,
                     adversary, deterministic: bool, threat: str = "multiplicative", precision: str | None = None):
    """jit(vmap over cells) of `outcomes_from`: one attack kind's episodes from their resets, the
    observations perturbed under `threat` (a white-box or Robust Sarsa attacker searches the same
    threat model), traced at matmul `precision` (None: the caller's scope)."""
    check_threat(threat)
    env = _grid_env(task, impl, action_repeat, episode_length)
    whitebox = isinstance(adversary, WhiteBoxAdversary)
    if hasattr(adversary, "threat") and adversary.threat != threat:  # searches its own copy of the ball
        adversary = replace(adversary, threat=threat)

    def cell(prot, adv, eta, kappa, mass, damping, state, key):
        with _at_precision(precision):
            if whitebox:
                adv = whitebox_state(prot, kappa, env.obs_size)
            game = Game(env, protagonist, adversary, eta, kappa, threat=threat)
            with scaled_model(env, mass, damping):
                return outcomes_from(game, prot, adv, state, key, deterministic)

    return jax.jit(jax.vmap(cell))


_EXECUTABLES: dict[tuple, object] = {}  # (program, argument signature) -> compiled; per process
_MAX_EXECUTABLES = 256  # a long-lived process (a sweep) drops what it no longer uses past this


def _signature(args) -> tuple:
    leaves, tree = jax.tree_util.tree_flatten(args)
    # arrays or their shapes; a weak type is part of what a compiled executable accepts
    return (tree,) + tuple((tuple(x.shape), str(x.dtype), bool(getattr(x, "weak_type", False))) for x in leaves)


def _shapes(info):
    """A lowered or compiled program's outputs as plain shapes (no sharding or layout to impose)."""
    return jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=x.weak_type), info)


def grid_executables(batches: list[tuple[GridKey, tuple, tuple]], log=print) -> list[tuple]:
    """[(group key, reset arguments, rollout arguments)] -> [(reset, rollout) executables].

    The rollout's arguments are those before the reset's outputs (its state and key), which come
    last. Every program not yet compiled in this process is compiled now, all of them together
    (`compiling.compile_together`); the same reset serves all groups of a task and shape.
    """
    from asabench.compiling import compile_together

    names, todo = [], {}
    for key, reset_args, rollout_args in batches:
        reset = _reset_program(*key.reset())
        rollout = _rollout_program(*key.rollout())
        r_name = (reset, _signature(reset_args))
        if r_name not in _EXECUTABLES and r_name not in todo:
            todo[r_name] = reset.lower(*reset_args)
        state = _shapes((todo[r_name] if r_name in todo else _EXECUTABLES[r_name]).out_info)
        o_name = (rollout, _signature((rollout_args, state)))
        if o_name not in _EXECUTABLES and o_name not in todo:
            todo[o_name] = rollout.lower(*rollout_args, *state)
        names.append((r_name, o_name))
    if todo:
        t0 = time.time()
        if len(_EXECUTABLES) + len(todo) > _MAX_EXECUTABLES:  # keep what this call uses
            keep = {name: _EXECUTABLES[name] for pair in names for name in pair if name in _EXECUTABLES}
            _EXECUTABLES.clear()
            _EXECUTABLES.update(keep)
        _EXECUTABLES.update(zip(todo, compile_together(list(todo.values()))))
        log(f"compiled {len(todo)} evaluation program(s) in {time.time() - t0:.1f}s")
    return [(_EXECUTABLES[r], _EXECUTABLES[o]) for r, o in names]


def run_grid(executables: tuple, reset_args: tuple, rollout_args: tuple):
    """-> (returns [cells, episodes], diverged [cells, episodes]) of one batch of cells."""
    reset, rollout = executables
    state, key = reset(*reset_args)
    return rollout(*rollout_args, state, key)


def _key_for(run_id: str, episodes: int):
    """Common random numbers: every attack on a run starts from the same initial states."""
    digest = hashlib.sha256(f"{run_id}:{episodes}".encode()).digest()
    return jax.random.PRNGKey(int.from_bytes(digest[:4], "little"))


class PolicyCache:
    """Loads each run's policy once per process."""

    def __init__(self, registry):
        self.registry = registry
        self._cache: dict[str, tuple] = {}

    def get(self, run_id: str):
        from asabench.runner import load_policy

        run_id = self.registry.get_run(run_id)["run_id"]
        if run_id not in self._cache:
            self._cache[run_id] = load_policy(self.registry, run_id)
        return self._cache[run_id]


def require_completed(run: dict, role: str = "run", registry=None) -> None:
    """Only a finished policy is evaluated or used as an attacker: a paused run's checkpoint would
    be stored under the same evaluation identity as the final policy and outlive it."""
    if run["status"] != "completed":
        shown = registry.shown_status(run) if registry is not None else run["status"]  # as `ls` shows it
        if shown == "running":  # a live process has it: --resume would be refused as busy (issue 44)
            raise AttackError(f"{role} {run['run_id']} is being trained by pid {run.get('pid')} on host "
                              f"{run.get('host')}; wait for it to finish, then run this again")
        raise AttackError(f"{role} {run['run_id']} is {shown}, not completed; finish it first "
                          f"(asabench train --resume; for an attacker, rerun asabench attack)")


def resolve_cell(registry, cell: EvalCell) -> EvalCell:
    """The cell with full run ids (prefixes resolved among protagonists and attackers), checked to
    name a completed protagonist and, if any, a completed attacker."""
    run = registry.get_run(cell.run_id, kind="train")
    if run["kind"] != "train":
        raise AttackError(f"run {run['run_id']} is an attacker; evaluate a protagonist (a 'train' run)")
    require_completed(run, registry=registry)
    cell = replace(cell, run_id=run["run_id"])
    if cell.attacker:
        attacker = registry.get_run(cell.attacker, kind="attack")
        if attacker["kind"] != "attack":
            raise AttackError(f"--attacker {attacker['run_id']} is a protagonist; name an attacker (asabench attack trains one)")
        require_completed(attacker, "attacker", registry)
        cell = replace(cell, attacker=attacker["run_id"])
    return cell


@dataclass(frozen=True)
class MeanAdversary:
    """A learned adversary that acts with its mean perturbation (an evaluation's attacker_mode
    'mean'): its `sample` is the inner network's `mode`, so evaluation code needs no flag."""

    inner: Adversary

    @property
    def learned(self) -> bool:
        return self.inner.learned

    @property
    def obs_size(self) -> int:
        return self.inner.obs_size

    @property
    def action_size(self) -> int:
        return self.inner.action_size

    def sample(self, params, obs, key):
        a_s, a_a = self.inner.mode(params, obs, key)
        return a_s, a_a, None, jnp.zeros(obs.shape[:-1], obs.dtype)

    def mode(self, params, obs, key=None):
        return self.inner.mode(params, obs, key)


def _adversary_for(cell: EvalCell, cfg, policies: PolicyCache, d_s: int, d_a: int, protagonist: Protagonist):
    """-> (adversary network, its PlayerState) for one cell (the state None for a white-box
    attacker, which is built from the victim inside the program)."""
    net, state = _adversary_sampling(cell, cfg, policies, d_s, d_a, protagonist)
    if cell.attacker_mode == "mean":
        net = MeanAdversary(net)
    return net, state


def _adversary_sampling(cell: EvalCell, cfg, policies: PolicyCache, d_s: int, d_a: int, protagonist: Protagonist):
    kind = get_attack(cell.attack)
    check_budgets(kind, cell.eta, cell.kappa)
    none_stats = init_stats(d_s)
    if kind.family == "none":
        return Adversary("none", d_s, d_a), PlayerState({}, None, none_stats)
    if kind.family == "random":
        return Adversary("random", d_s, d_a, target=kind.target), PlayerState({}, None, none_stats)
    if kind.family == "whitebox":
        objective, hybrid = kind.name.split("-")[0], kind.target == "hybrid"
        if kind.name in WHITEBOX_PGD:  # the portfolio's strong search
            from asabench.attacks.whitebox import portfolio_variant

            return portfolio_variant(objective, protagonist, d_s, d_a, random_action=hybrid, threat=cell.threat), None
        # the original 10-step search, as stored results were made with it
        net = WhiteBoxAdversary(objective, protagonist, d_s, d_a, random_action=hybrid)
        return net, None
    if kind.family in OPTIMISED:
        from asabench.portfolio import load_artifact_adversary

        _, policy, _ = policies.get(cell.run_id)
        prot_state = PlayerState(policy["protagonist"]["params"], None, policy["protagonist"]["stats"])
        return load_artifact_adversary(policies.registry, cell, protagonist, prot_state)
    if kind.family == "co-trained":
        owner_cfg, policy, _ = policies.get(cell.run_id)
        method = get_method(owner_cfg.method)
        if not method.learned:
            raise AttackError(f"run {cell.run_id} ({owner_cfg.method}) has no learned adversary to use as an attacker")
        unused = [f"{name}={v:g}" for name, v, used in (("eta", cell.eta, method.perturbs_action),
                                                         ("kappa", cell.kappa, method.perturbs_observation))
                  if v > 0 and not used]
        if unused:
            raise AttackError(f"the co-trained adversary of {cell.run_id} ({method.label}) cannot use "
                              f"{', '.join(unused)}; it perturbs "
                              f"{'actions (eta)' if method.perturbs_action else 'observations (kappa)'} only")
        net = Adversary(method.adversary, d_s, d_a, owner_cfg.adversary_hidden_layer_sizes, owner_cfg.value_hidden_layer_sizes)
        return net, PlayerState(policy["adversary"]["params"], None, policy["adversary"]["stats"])
    if not cell.attacker:
        raise AttackError(f"attack '{cell.attack}' is learned: name the attacker run (asabench attack trains one)")
    a_cfg, a_policy, a_desc = policies.get(cell.attacker)
    # An attacker trained against another victim (a transfer attack) is allowed, on the same task.
    if a_cfg.env != cfg.env or (a_desc["obs_size"], a_desc["action_size"]) != (d_s, d_a):
        raise AttackError(f"attacker run {cell.attacker} was trained on {a_cfg.env}, but run {cell.run_id} "
                          f"is {cfg.env}; use an attacker of the same task")
    if get_method(a_cfg.method).adversary != get_method(kind.method).adversary:
        raise AttackError(f"attacker run {cell.attacker} is a '{a_cfg.method}' adversary, not a '{cell.attack}' attacker")
    net = Adversary(get_method(a_cfg.method).adversary, d_s, d_a, a_cfg.adversary_hidden_layer_sizes,
                    a_cfg.value_hidden_layer_sizes)
    return net, PlayerState(a_policy["adversary"]["params"], None, a_policy["adversary"]["stats"])


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *trees)


def check_cell(cell: EvalCell) -> None:
    """Reject a cell no evaluation can run, before anything is planned, trained or stored."""
    kind = get_attack(cell.attack)
    check_budgets(kind, cell.eta, cell.kappa)
    if cell.threat not in THREAT_MODELS:
        raise AttackError(f"unknown observation threat model '{cell.threat}'; valid: {', '.join(THREAT_MODELS)}")
    if cell.threat != "multiplicative" and cell.backend != "mjx":
        raise AttackError(f"the {cell.threat} threat model is evaluated on the mjx backend only "
                          f"(got backend '{cell.backend}')")
    if cell.attacker_mode not in ATTACKER_MODES:
        raise AttackError(f"unknown attacker mode '{cell.attacker_mode}'; valid: {', '.join(ATTACKER_MODES)}")
    if cell.attacker_mode == "mean" and kind.family not in ("learned", "co-trained"):
        raise AttackError(f"attacker mode 'mean' is for learned and co-trained attackers, not '{cell.attack}' "
                          f"({kind.family})")
    if kind.family in OPTIMISED and not cell.artifact:
        raise AttackError(f"attack '{cell.attack}' is optimised against each victim first: `asabench eval --attack "
                          f"{cell.attack}` or `asabench robustness` runs that step")
    if cell.artifact and kind.family not in OPTIMISED:
        raise AttackError(f"an artefact goes only with an optimised attack ({', '.join(OPTIMISED)}), "
                          f"not '{cell.attack}'")
    if not (MASS_RANGE[0] - 1e-9 <= cell.mass_scale <= 4.0 and 0.0 < cell.damping_scale <= 4.0):
        raise AttackError(f"a mass scale must lie in [{MASS_RANGE[0]:g}, 4] and a damping scale in (0, 4] "
                          f"(got {cell.mass_scale:g}, {cell.damping_scale:g}); the paper's range is 0.25-2.0")
    if cell.episodes <= 0:
        raise AttackError(f"--episodes must be positive (got {cell.episodes})")


def evaluate_cells(registry, cells: list[EvalCell], *, force: bool = False, chunk: int = 64,
                   log=print, on_cells=None) -> list[str]:
    """Fill the cells missing from the registry, batching cells that share a program.

    Each group's programs are traced, compiled and run at its protagonist run's matmul precision
    (`precision.scoped(cfg.matmul_precision)`), never at JAX's default (TF32 on GPUs), and JAX's
    global setting is left as it was. `on_cells(n)` is called after each batch of n cells is stored."""
    from asabench import precision
    from asabench.registry import make_eval_id

    policies = PolicyCache(registry)
    todo, ids = [], []
    for cell in cells:
        cell = resolve_cell(registry, cell)
        if cell.backend != "mjx":
            raise AttackError(f"backend '{cell.backend}' is served by evaluate_dmc, not the MJX grid")
        check_cell(cell)
        ids.append(make_eval_id(cell.spec()))
        if force or not registry.has_evaluation(cell.spec()):
            todo.append(cell)
    if not todo:
        return ids
    groups: dict[tuple, list] = {}
    for cell in todo:
        cfg, policy, desc = policies.get(cell.run_id)
        d_s, d_a = desc["obs_size"], desc["action_size"]
        protagonist = Protagonist(d_s, d_a, cfg.policy_hidden_layer_sizes, cfg.value_hidden_layer_sizes)
        adv_net, adv_state = _adversary_for(cell, cfg, policies, d_s, d_a, protagonist)
        key = GridKey(cfg.env, cfg.impl, cfg.action_repeat, cfg.episode_length, protagonist, adv_net, cell.episodes,
                      cell.deterministic, cell.threat, cfg.matmul_precision)
        prot_state = PlayerState(policy["protagonist"]["params"], None, policy["protagonist"]["stats"])
        if adv_state is None:  # white-box: filled inside the program from the victim
            adv_state = PlayerState({}, None, init_stats(d_s))
        groups.setdefault(key, []).append((cell, prot_state, adv_state, cfg))
    # One batch size per task and episode count, however many cells each attack kind has: every
    # batch has one shape (no recompiles), and all the groups of a task share one reset program;
    # padding a small group costs less than compiling a second reset.
    largest: dict[tuple, int] = {}
    for key, members in groups.items():
        largest[key.reset()] = max(largest.get(key.reset(), 0), len(members))
    plan = []  # (group key, its cells, the batch size of its group)
    for key, members in groups.items():
        size = min(chunk, largest[key.reset()])
        plan += [(key, members[start:start + chunk], size) for start in range(0, len(members), chunk)]
    for level in dict.fromkeys(key.precision for key, _, _ in plan):  # the runs' precisions, usually one
        # A stop acts at the batch loop's checks, never inside JAX's tracing or compiling (interrupt.deferred).
        with precision.scoped(level), interrupt.deferred():
            _run_plan(registry, [p for p in plan if p[0].precision == level], log, on_cells)
    return ids


def _run_plan(registry, plan: list, log, on_cells) -> None:
    """Compile every program of `plan` together, then run its batches and store their rows."""
    firsts = {key: _batch_args(part, size) for key, part, size in reversed(plan)}
    interrupt.check()  # a stop request swallowed earlier: before minutes of compiling
    grid_executables([(k, *args) for k, args in firsts.items()], log)  # every program, compiled together
    for key, part, size in plan:
        interrupt.check()
        t0 = time.time()
        args = firsts.pop(key) if key in firsts else _batch_args(part, size)  # a group's chunks are consecutive
        returns, diverged = run_grid(grid_executables([(key, *args)], log)[0], *args)
        returns, diverged = map(np.asarray, jax.device_get((returns, diverged)))
        for (cell, *_), r, d in zip(part, returns, diverged):
            registry.put_evaluation({**cell.spec(), "returns": [float(x) for x in r],
                                     "diverged": int(d.sum()), "code_version": provenance.code_version(),
                                     "device": provenance.device_description()})
        lost = int(diverged[:len(part)].sum())
        note = f"; {lost} episode(s) diverged (their returns stop there)" if lost else ""
        log(f"evaluated {len(part)} cell(s) of {key.task} / {part[0][0].attack} in {time.time() - t0:.1f}s{note}")
        if on_cells is not None:
            on_cells(len(part))


def _batch_args(part: list, size: int) -> tuple[tuple, tuple]:
    """(reset arguments, rollout arguments) of a batch of cells, padded to `size` with its last."""
    padded = part + [part[-1]] * (size - len(part))
    cells = [m[0] for m in padded]
    f32 = lambda xs: jnp.asarray(xs, jnp.float32)  # noqa: E731
    mass, damping = f32([c.mass_scale for c in cells]), f32([c.damping_scale for c in cells])
    keys = jnp.stack([_key_for(c.run_id, c.episodes) for c in cells])
    return ((mass, damping, keys),
            (_stack([m[1] for m in padded]), _stack([m[2] for m in padded]),
             f32([c.eta for c in cells]), f32([c.kappa for c in cells]), mass, damping))
