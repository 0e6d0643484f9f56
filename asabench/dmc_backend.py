"""Sim-to-sim evaluation: run policies trained on MuJoCo Playground (MJX) in dm_control (C MuJoCo).

Backends (the `backend` field of an evaluation cell; flags are joined with '+'):

- ``dm_control``: dm_control's own suite task -- its MJCF model (solver, integrator, iterations,
  contact settings and geometry as shipped with dm_control) and its observation and reward code
  -- with Playground's conventions everywhere else: Playground's *timing* (physics timestep =
  Playground ``sim_dt``, ``n_sub_steps = ctrl_dt / sim_dt``); MJX's step semantics (a plain
  ``mj_step``, so kinematics and sensors read after a step are those computed at the start of
  its last sub-step, exactly as after ``mjx.step`` -- the observation vector is Playground's
  function of the simulator state); and Playground's initial-state distribution, drawn from the
  same keys as the MJX evaluation (`evaluation._key_for`), so episode i starts from the same
  state in both simulators (tasks in `PLAYGROUND_INIT`; the others use dm_control's own).
- ``+pgmodel``: Playground's model instead (its compiled ``MjModel``: Playground's XML and
  Python-side edits), stepped by C MuJoCo through dm_control's task code. The same MDP as
  training; only the engine differs (C, float64, vs MJX, float32). It reproduces MJX returns.
- ``+dminit``: dm_control's own initial-state distribution (``task.initialize_episode``).
- ``+dmtiming``: dm_control's native physics timestep (the control period stays Playground's
  ``ctrl_dt``, so the policy's clock and the episode duration are unchanged).
- ``+legacy``: dm_control's default ``legacy_step`` (positions and velocities brought up to
  date after each step, so orientation observations are one sub-step fresher than in training).
  This alone moves a trained Pendulum policy's return at mass x1.5 from 432 to 725.

Timing as shipped (Playground ctrl_dt / sim_dt vs dm_control control / physics timestep):
PendulumSwingup 0.02/0.01 (2 sub-steps) vs 0.02/0.02 (1); FingerSpin 0.02/0.005 (4) vs 0.02/0.01
(2); CheetahRun 0.01/0.01 vs 0.01/0.01. Control periods agree for every task in `DMC_TASKS`;
physics timesteps also differ for Fish, Reacher and Swimmer, hence the default above.

Observation adapters (`ADAPTERS`) turn dm_control's OrderedDict observation (plus the physics,
where Playground defines a field differently) into exactly Playground's vector; `dmc_checks.check_adapter`
verifies that on random states (same qpos/qvel/ctrl in both simulators, ``mjx.forward`` vs
``physics.forward()``). Differences found that way: pendulum's orientation is (zz, xz) in
dm_control but (xz, zz) in Playground; finger's velocity comes from jointvel sensors in
dm_control but is ``qvel`` in Playground (equal after a forward, not after an ``mj_step``);
fish orders (joint_angles, upright, ...) vs Playground's (upright, joint_angles, ...); walker's
"height" is the torso's xpos z in dm_control but its xmat zz in Playground.

Episodes: ``ceil(episode_length / action_repeat)`` agent steps of ``action_repeat`` env steps
each (rewards summed), no time limit from dm_control, as `envs.TaskEnv`. A dm_control
`PhysicsError` (divergence) ends the episode, like Playground's NaN termination.

The policy maths is `evaluation.episode_returns`'s, as one jitted batched call per agent step
for all N episodes; the per-step keys are the same as the MJX scan's, so a random attacker draws
the same noise in both backends.
"""

from __future__ import annotations

import copy
import functools
import os
import time
from dataclasses import dataclass, replace
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from asabench.evaluation import (EvalCell, PolicyCache, _adversary_for, _key_for, check_cell, evaluation_action,
                                 resolve_cell, whitebox_state)
from asabench.networks import Protagonist
from asabench.normalizer import init_stats
from asabench.ppo import PlayerState
from asabench.rollout import Game

# -- Playground name -> dm_control (domain, task) -------------------------------------------------

DMC_TASKS: dict[str, tuple[str, str]] = {
    "AcrobotSwingup": ("acrobot", "swingup"),
    "AcrobotSwingupSparse": ("acrobot", "swingup_sparse"),
    "BallInCup": ("ball_in_cup", "catch"),
    "CartpoleBalance": ("cartpole", "balance"),
    "CartpoleBalanceSparse": ("cartpole", "balance_sparse"),
    "CartpoleSwingup": ("cartpole", "swingup"),
    "CartpoleSwingupSparse": ("cartpole", "swingup_sparse"),
    "CheetahRun": ("cheetah", "run"),
    "FingerSpin": ("finger", "spin"),
    "FingerTurnEasy": ("finger", "turn_easy"),
    "FingerTurnHard": ("finger", "turn_hard"),
    "FishSwim": ("fish", "swim"),
    "HopperHop": ("hopper", "hop"),
    "HopperStand": ("hopper", "stand"),
    "HumanoidRun": ("humanoid", "run"),
    "HumanoidStand": ("humanoid", "stand"),
    "HumanoidWalk": ("humanoid", "walk"),
    "PendulumSwingup": ("pendulum", "swingup"),
    "PointMass": ("point_mass", "easy"),
    "ReacherEasy": ("reacher", "easy"),
    "ReacherHard": ("reacher", "hard"),
    "SwimmerSwimmer6": ("swimmer", "swimmer6"),
    "WalkerRun": ("walker", "run"),
    "WalkerStand": ("walker", "stand"),
    "WalkerWalk": ("walker", "walk"),
}

BACKEND = "dm_control"
FLAGS = ("pgmodel", "dminit", "dmtiming", "legacy")


class DMCError(ValueError):
    """A dm_control evaluation request that cannot be served; the message is one line."""


# -- observation adapters ---------------------------------------------------------------------------

Adapter = Callable[[Mapping[str, np.ndarray], Any], np.ndarray]


def _cat(*keys: str) -> Adapter:
    """Concatenate dm_control observation fields in the given (Playground's) order."""

    def adapt(obs, physics=None):
        return np.concatenate([np.ravel(obs[k]) for k in keys])

    return adapt


def _pendulum(obs, physics=None):
    zz, xz = np.ravel(obs["orientation"])  # dm_control: (zz, xz); Playground: (xz, zz)
    return np.concatenate([[xz, zz], np.ravel(obs["velocity"])])


def _finger(*extra: str) -> Adapter:
    # dm_control's 'velocity' reads the jointvel sensors; Playground uses data.qvel. They agree
    # after mj_forward but not after mj_step (sensors are from the start of the last sub-step).
    def adapt(obs, physics):
        parts = [np.ravel(obs["position"]), np.asarray(physics.data.qvel), np.ravel(obs["touch"])]
        return np.concatenate(parts + [np.ravel(obs[k]) for k in extra])

    return adapt


def _walker(obs, physics):
    # Playground's 'height' is the torso's xmat zz, dm_control's the torso's xpos z.
    return np.concatenate([np.ravel(obs["orientations"]), [physics.named.data.xmat["torso", "zz"]],
                           np.ravel(obs["velocity"])])


_HUMANOID = _cat("joint_angles", "head_height", "extremities", "torso_vertical", "com_velocity", "velocity")
_CARTPOLE = _cat("position", "velocity")  # one pole: (cart, zz, xz) in both
_REACHER = _cat("position", "to_target", "velocity")

ADAPTERS: dict[str, Adapter] = {
    "AcrobotSwingup": _cat("orientations", "velocity"),
    "AcrobotSwingupSparse": _cat("orientations", "velocity"),
    "BallInCup": _cat("position", "velocity"),
    "CartpoleBalance": _CARTPOLE,
    "CartpoleBalanceSparse": _CARTPOLE,
    "CartpoleSwingup": _CARTPOLE,
    "CartpoleSwingupSparse": _CARTPOLE,
    "CheetahRun": _cat("position", "velocity"),
    "FingerSpin": _finger(),
    "FingerTurnEasy": _finger("target_position", "dist_to_target"),
    "FingerTurnHard": _finger("target_position", "dist_to_target"),
    "FishSwim": _cat("upright", "joint_angles", "target", "velocity"),
    "HopperHop": _cat("position", "velocity", "touch"),
    "HopperStand": _cat("position", "velocity", "touch"),
    "HumanoidRun": _HUMANOID,
    "HumanoidStand": _HUMANOID,
    "HumanoidWalk": _HUMANOID,
    "PendulumSwingup": _pendulum,
    "PointMass": _cat("position", "velocity"),
    "ReacherEasy": _REACHER,
    "ReacherHard": _REACHER,
    "SwimmerSwimmer6": _cat("joints", "to_target", "body_velocities"),
    "WalkerRun": _walker,
    "WalkerStand": _walker,
    "WalkerWalk": _walker,
}


def adapt_observation(task: str, obs: Mapping[str, np.ndarray], physics) -> np.ndarray:
    """dm_control's observation dict -> Playground's observation vector (float32)."""
    return np.asarray(ADAPTERS[task](obs, physics), np.float32)


# -- settings and environments ----------------------------------------------------------------------

@dataclass(frozen=True)
class DMCSettings:
    pgmodel: bool = False
    """Playground's compiled MjModel instead of dm_control's."""
    dminit: bool = False
    """dm_control's initial-state distribution instead of Playground's (same keys as MJX)."""
    dmtiming: bool = False
    """dm_control's native physics timestep instead of Playground's sim_dt."""
    legacy: bool = False
    """dm_control's legacy_step (kinematics refreshed after each step) instead of mjx.step's semantics."""

    @property
    def legacy_step(self) -> bool:
        return self.legacy

    @property
    def backend(self) -> str:
        return "+".join([BACKEND] + [f for f in FLAGS if getattr(self, f)])


def parse_backend(backend: str) -> DMCSettings:
    parts = str(backend).split("+")
    if parts[0] != BACKEND or len(set(parts[1:])) != len(parts) - 1 or not set(parts[1:]) <= set(FLAGS):
        raise DMCError(f"backend '{backend}' is not a dm_control backend; use 'dm_control' optionally "
                       f"with +{', +'.join(FLAGS)}")
    return DMCSettings(**{f: f in parts[1:] for f in FLAGS})


def _check_task(task: str):
    if task not in DMC_TASKS:
        raise DMCError(f"task '{task}' has no dm_control equivalent here; known: {', '.join(DMC_TASKS)}")


@functools.cache
def playground_timing(task: str) -> tuple[float, float]:
    """(ctrl_dt, sim_dt) of Playground's default config for the task."""
    from mujoco_playground._src import dm_control_suite

    cfg = dm_control_suite.get_default_config(task)
    return float(cfg.ctrl_dt), float(cfg.sim_dt)


def _n_steps(control_dt: float, physics_dt: float) -> int:
    n = control_dt / physics_dt
    if n < 1 - 1e-9 or abs(n - round(n)) > 1e-6:
        raise DMCError(f"control period {control_dt} is not a multiple of the physics timestep {physics_dt}")
    return int(round(n))


def _flatten_mocap(model) -> None:
    """Move mocap bodies' offsets into their geoms and sites (body at the origin).

    Playground turns dm_control's fixed targets into mocap bodies; dm_control's task code then
    positions the target geom/site in world coordinates, which is right only for a body at 0.
    """
    for b in range(model.nbody):
        if model.body_mocapid[b] < 0:
            continue
        offset = np.array(model.body_pos[b])
        model.geom_pos[model.geom_bodyid == b] += offset
        model.site_pos[model.site_bodyid == b] += offset
        model.body_pos[b] = 0.0


def make_env(task: str, settings: DMCSettings = DMCSettings(), seed: int | None = None):
    """A dm_control `control.Environment` for a Playground task, with the requested model and timing."""
    # Nothing here renders, but dm_control tries OpenGL backends on import, and on a machine
    # without a display GLFW prints an X11 warning that reads like a failure. A user's choice stands.
    os.environ.setdefault("MUJOCO_GL", "disable")
    from dm_control import suite
    from dm_control.mujoco import wrapper
    from dm_control.rl import control

    _check_task(task)
    domain, name = DMC_TASKS[task]
    base = suite.load(domain, name, task_kwargs={"random": seed})
    physics, dm_task = base.physics, base.task
    native_dt = float(physics.model.opt.timestep)
    ctrl_dt, sim_dt = playground_timing(task)
    if settings.pgmodel:
        from asabench import tasks

        model = copy.copy(tasks.load_env(task, "jax").mj_model)
        _flatten_mocap(model)
        physics = type(physics).from_model(wrapper.MjModel(model))
    physics.model.opt.timestep = native_dt if settings.dmtiming else sim_dt
    n_sub = _n_steps(ctrl_dt, float(physics.model.opt.timestep))
    return control.Environment(physics, dm_task, time_limit=float("inf"), n_sub_steps=n_sub,
                               legacy_step=settings.legacy_step)


# -- Playground's initial-state distributions (same keys, same draws as Playground's reset) ----------

def _pg_pendulum(key, m):
    _, rng1 = jax.random.split(key)
    hinge = int(m.jnt_qposadr[m.joint("hinge").id])
    return jnp.zeros(m.nq).at[hinge].set(jax.random.uniform(rng1) * jnp.pi)


def _pg_finger(key, m):
    _, rng1 = jax.random.split(key, 2)
    lo, hi = np.array(m.jnt_range[:2, 0]), np.array(m.jnt_range[:2, 1])
    qpos = jnp.zeros(m.nq).at[:2].set(jax.random.uniform(rng1, (2,), minval=lo, maxval=hi))
    return qpos.at[2].set(jax.random.uniform(rng1, minval=-jnp.pi, maxval=jnp.pi))


def _pg_cheetah(key, m):
    _, rng1 = jax.random.split(key, 2)
    lo, hi = np.array(m.jnt_range[3:, 0]), np.array(m.jnt_range[3:, 1])
    return jnp.zeros(m.nq).at[3:].set(jax.random.uniform(rng1, (m.nq - 3,), minval=lo, maxval=hi))


PLAYGROUND_INIT: dict[str, tuple[Callable, int]] = {
    # task -> (key, model -> initial qpos (qvel zero), zero-control settling steps afterwards)
    "PendulumSwingup": (_pg_pendulum, 0),
    "FingerSpin": (_pg_finger, 0),
    "CheetahRun": (_pg_cheetah, 200),
}


class _ModelInfo:
    """The few model fields the samplers read, hashable so the jitted sampler can be cached."""

    def __init__(self, model):
        self.nq = int(model.nq)
        self.jnt_range = np.array(model.jnt_range)
        self.jnt_qposadr = np.array(model.jnt_qposadr)
        self._names = {model.joint(j).name: j for j in range(model.njnt)}
        self._key = (self.nq, self.jnt_range.tobytes(), self.jnt_qposadr.tobytes())

    def joint(self, name):
        return type("Joint", (), {"id": self._names[name]})

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, _ModelInfo) and self._key == other._key


@functools.lru_cache(maxsize=64)
def _init_program(task: str, info: _ModelInfo):
    fn, _ = PLAYGROUND_INIT[task]
    return jax.jit(jax.vmap(lambda k: fn(k, info)))


def playground_initial_qpos(task: str, keys, model) -> np.ndarray:
    """[N, nq] initial qpos Playground's reset draws from `keys` (before any settling steps)."""
    return np.asarray(_init_program(task, _ModelInfo(model))(jnp.asarray(keys)), np.float64)


# -- episodes -----------------------------------------------------------------------------------------

class _Pool:
    """dm_control environments per (task, settings), created once per process and reused.

    Each key keeps an untouched template (built by `make_env` and reset once, so task-side model
    edits such as finger spin's hinge damping are in its base masses and dampings); episode
    environments are copies of it (about 1 ms each instead of about 90 ms for `suite.load`).
    """

    def __init__(self):
        self._envs: dict[tuple, list] = {}
        self._templates: dict[tuple, Any] = {}

    def get(self, task: str, settings: DMCSettings, n: int) -> list:
        from dm_control.rl import control

        key = (task, settings)
        if key not in self._templates:
            template = make_env(task, settings, seed=0)
            template.reset()
            m = template.physics.model
            template._asabench_base = (np.array(m.body_mass), np.array(m.body_inertia), np.array(m.dof_damping))
            self._templates[key] = template
        template = self._templates[key]
        envs = self._envs.setdefault(key, [])
        while len(envs) < n:
            env = control.Environment(template.physics.copy(share_model=False), copy.deepcopy(template.task),
                                      time_limit=float("inf"), n_sub_steps=template._n_sub_steps,
                                      legacy_step=settings.legacy_step)
            env._asabench_base = template._asabench_base
            envs.append(env)
        return envs[:n]


_POOL = _Pool()


def _set_scales(env, mass_scale: float, damping_scale: float) -> None:
    mass, inertia, damping = env._asabench_base
    m = env.physics.model
    m.body_mass[:] = mass * mass_scale
    m.body_inertia[:] = inertia * mass_scale
    m.dof_damping[:] = damping * damping_scale


def reset_env(env, task: str, settings: DMCSettings, key, seed: int, mass_scale=1.0, damping_scale=1.0,
              qpos0=None) -> np.ndarray:
    """Start an episode (scaled model; Playground's or dm_control's initial state) -> observation."""
    _set_scales(env, mass_scale, damping_scale)
    env.task._random = np.random.RandomState(seed)
    ts = env.reset()
    _set_scales(env, mass_scale, damping_scale)  # undo task-side resets of damping etc.
    physics = env.physics
    if not settings.dminit and task in PLAYGROUND_INIT:
        if qpos0 is None:
            qpos0 = playground_initial_qpos(task, key[None], physics.model)[0]
        with physics.reset_context():
            physics.data.qpos[:] = qpos0
        settle = PLAYGROUND_INIT[task][1]
        if settle:
            physics.data.ctrl[:] = 0.0
            physics.step(settle)
            physics.data.time = 0.0
        obs = env.task.get_observation(physics)
    else:
        obs = ts.observation
    return adapt_observation(task, obs, physics)


def step_env(env, task: str, action, repeat: int):
    """`repeat` env steps with one action -> (summed reward, observation, diverged)."""
    from dm_control.rl.control import PhysicsError

    physics, dm_task = env.physics, env.task
    n_sub = env._n_sub_steps
    total = 0.0
    try:
        for _ in range(repeat):
            dm_task.before_step(action, physics)
            physics.step(n_sub)
            dm_task.after_step(physics)
            total += float(dm_task.get_reward(physics))
    except PhysicsError:
        return total, None, True
    return total, adapt_observation(task, dm_task.get_observation(physics), physics), False


@functools.lru_cache(maxsize=64)
def _action_program(protagonist: Protagonist, adversary, deterministic: bool, threat: str | None = None):
    """jit: (prot, adv, obs [N, d_s], step key, eta, kappa) -> env actions [N, d_a], as MJX evaluation acts.

    `threat`: the observation threat model; None takes the adversary's own (a white-box or Robust
    Sarsa attacker searches one), else the paper's multiplicative one."""
    from asabench.attacks.whitebox import WhiteBoxAdversary

    whitebox = isinstance(adversary, WhiteBoxAdversary)
    threat = threat or getattr(adversary, "threat", "multiplicative")
    if getattr(adversary, "threat", threat) != threat:
        adversary = replace(adversary, threat=threat)

    def act(prot, adv, obs, k, eta, kappa):
        if whitebox:
            adv = whitebox_state(prot, kappa, protagonist.obs_size)
        game = Game(None, protagonist, adversary, eta, kappa, threat=threat)
        return evaluation_action(game, prot, adv, obs, k, deterministic)

    return jax.jit(act)


def _seed_for(key) -> int:
    """A numpy seed for dm_control's own randomness (initial states with +dminit) from a JAX key."""
    return int(np.asarray(key).ravel()[-1]) & 0x7FFFFFFF


def dmc_episode_returns(task: str, protagonist: Protagonist, adversary, prot: PlayerState, adv: PlayerState,
                        key, num_episodes: int, *, action_repeat: int, episode_length: int, eta=0.0, kappa=0.0,
                        deterministic: bool = True, mass_scale=1.0, damping_scale=1.0,
                        settings: DMCSettings = DMCSettings(), stats: dict | None = None) -> np.ndarray:
    """-> [num_episodes] returns, the dm_control counterpart of `evaluation.episode_returns`.

    Same key use: episode i starts from Playground's reset(split(key)[i + 1]), and agent step t
    uses split(split(key)[0], steps)[t] for the attacker and a sampled protagonist. `stats`, if
    given, receives timings and the number of diverged episodes.
    """
    from dm_control.rl.control import PhysicsError

    _check_task(task)
    t0 = time.perf_counter()
    repeat = int(action_repeat)
    steps = -(-int(episode_length) // repeat)
    keys = jax.random.split(key, num_episodes + 1)
    step_keys = np.asarray(jax.random.split(keys[0], steps))  # host rows: no per-step indexing op
    envs = _POOL.get(task, settings, num_episodes)
    qpos0 = None
    if not settings.dminit and task in PLAYGROUND_INIT:
        qpos0 = playground_initial_qpos(task, keys[1:], envs[0].physics.model)
    seeds = [_seed_for(k) for k in keys[1:]]
    obs = np.zeros((num_episodes, protagonist.obs_size), np.float32)
    alive = np.ones(num_episodes, bool)
    for i, env in enumerate(envs):
        try:
            obs[i] = reset_env(env, task, settings, keys[1 + i], seeds[i], mass_scale, damping_scale,
                               None if qpos0 is None else qpos0[i])
        except PhysicsError:  # diverged while settling: ends at once, as a NaN state does in MJX
            alive[i] = False
    t_reset = time.perf_counter()
    program = _action_program(protagonist, adversary, bool(deterministic))
    eta_j, kappa_j = np.float32(eta), np.float32(kappa)
    totals = np.zeros(num_episodes)
    t_policy = 0.0
    for t in range(steps):
        tp = time.perf_counter()
        actions = np.asarray(program(prot, adv, obs, step_keys[t], eta_j, kappa_j), np.float64)
        t_policy += time.perf_counter() - tp
        for i in np.flatnonzero(alive):
            reward, o, diverged = step_env(envs[i], task, actions[i], repeat)
            totals[i] += reward
            if diverged:
                alive[i] = False
            else:
                obs[i] = o
        if not alive.any():
            break
    if stats is not None:
        stats.update(reset_s=t_reset - t0, policy_s=t_policy, total_s=time.perf_counter() - t0,
                     diverged=int((~alive).sum()), agent_steps=steps)
    return totals


# -- cells and the registry ---------------------------------------------------------------------------

def _check_cell(cell: EvalCell):
    parse_backend(cell.backend)
    check_cell(cell)  # the MJX grid's checks: budgets, mass and damping scales, episodes


def _prepare(registry, cell: EvalCell, policies: PolicyCache):
    """Validate a cell and load what it needs -> (cell, cfg, protagonist, adversary, their states)."""
    if cell.backend == "mjx":
        cell = replace(cell, backend=BACKEND)
    _check_cell(cell)
    cell = resolve_cell(registry, cell)
    cfg, policy, desc = policies.get(cell.run_id)
    _check_task(cfg.env)
    d_s, d_a = desc["obs_size"], desc["action_size"]
    protagonist = Protagonist(d_s, d_a, cfg.policy_hidden_layer_sizes, cfg.value_hidden_layer_sizes)
    adv_net, adv_state = _adversary_for(cell, cfg, policies, d_s, d_a, protagonist)
    if adv_state is None:  # white-box: built from the victim inside the program
        adv_state = PlayerState({}, None, init_stats(d_s))
    prot_state = PlayerState(policy["protagonist"]["params"], None, policy["protagonist"]["stats"])
    return cell, cfg, protagonist, adv_net, prot_state, adv_state


def evaluate_dmc(registry, cell: EvalCell, log=print, *, policies: PolicyCache | None = None,
                 store: bool = True) -> list[float]:
    """Run `cell.episodes` episodes of the cell's run in dm_control; store the row; -> per-episode returns.

    A cell whose backend is still the default 'mjx' is run (and stored) as 'dm_control'.
    """
    from asabench import precision, provenance

    policies = policies or PolicyCache(registry)
    cell, cfg, protagonist, adv_net, prot_state, adv_state = _prepare(registry, cell, policies)
    settings = parse_backend(cell.backend)
    stats: dict = {}
    with precision.scoped(cfg.matmul_precision):  # the run's own, as in its training
        returns = dmc_episode_returns(
            cfg.env, protagonist, adv_net, prot_state, adv_state, _key_for(cell.run_id, cell.episodes),
            cell.episodes, action_repeat=cfg.action_repeat, episode_length=cfg.episode_length, eta=cell.eta,
            kappa=cell.kappa, deterministic=cell.deterministic, mass_scale=cell.mass_scale,
            damping_scale=cell.damping_scale, settings=settings, stats=stats)
    returns = [float(x) for x in returns]
    if store:
        registry.put_evaluation({**cell.spec(), "returns": returns, "diverged": stats["diverged"],
                                 "code_version": provenance.code_version(), "device": "cpu:dm_control"})
    note = f", {stats['diverged']} diverged" if stats.get("diverged") else ""
    log(f"evaluated {cfg.env} / {cell.attack} on {cell.backend}: {cell.episodes} episodes in "
        f"{stats['total_s']:.1f}s (mean return {np.mean(returns):.1f}{note})")
    return returns


def evaluate_dmc_cells(registry, cells: list[EvalCell], force: bool = False, log=print) -> list[str]:
    """Fill the dm_control cells missing from the registry (as `evaluate_cells`). -> eval ids."""
    from asabench.registry import make_eval_id

    policies = PolicyCache(registry)
    ids, todo = [], []
    for cell in cells:
        cell = _prepare(registry, cell, policies)[0]  # every cell is checked before any runs
        ids.append(make_eval_id(cell.spec()))
        if force or not registry.has_evaluation(cell.spec()):
            todo.append(cell)
    for cell in todo:
        evaluate_dmc(registry, cell, log=log, policies=policies)
    return ids
