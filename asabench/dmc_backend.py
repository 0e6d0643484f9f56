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
where Playground defines a field differently) into exactly Playground's vector; `check_adapter`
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
import time
from dataclasses import dataclass, replace
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from asabench.evaluation import MASS_RANGE, EvalCell, PolicyCache, _adversary_for, _identity_stats, _key_for
from asabench.networks import Adversary, Protagonist
from asabench.perturbation import perturb_action, perturb_observation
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
def _action_program(protagonist: Protagonist, adversary, deterministic: bool):
    """jit: (prot, adv, obs [N, d_s], step key, eta, kappa) -> env actions [N, d_a].

    The body of `evaluation.episode_returns`'s scan step, minus the environment.
    """
    from asabench.attacks.whitebox import WhiteBoxAdversary

    whitebox = isinstance(adversary, WhiteBoxAdversary)

    def act(prot, adv, obs, k, eta, kappa):
        if whitebox:
            adv = PlayerState(params={"victim": {"params": prot.params, "stats": prot.stats}, "kappa": kappa},
                              opt_state=None, stats=_identity_stats(protagonist.obs_size))
        game = Game(None, protagonist, adversary, eta, kappa)
        k_a, k_p = jax.random.split(k)
        a_s, a_a, _, _ = game.perturbation(adv, obs, k_a)
        obs_p = perturb_observation(obs, a_s, game.kappa)
        x = game.protagonist_input(prot, obs_p)
        if deterministic:
            action = protagonist.mode(prot.params, x)
        else:
            action = protagonist.sample(prot.params, x, k_p)[0]
        return perturb_action(action, a_a, game.eta)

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
    if not (MASS_RANGE[0] - 1e-9 <= cell.mass_scale <= 4.0 and 0.0 < cell.damping_scale <= 4.0):
        raise DMCError("mass and damping scales must be positive (the paper's range is 0.25-2.0)")
    if cell.episodes <= 0:
        raise DMCError(f"--episodes must be positive (got {cell.episodes})")


def _prepare(registry, cell: EvalCell, policies: PolicyCache):
    """Validate a cell and load what it needs -> (cell, cfg, protagonist, adversary, their states)."""
    if cell.backend == "mjx":
        cell = replace(cell, backend=BACKEND)
    _check_cell(cell)
    cell = replace(cell, run_id=registry.get_run(cell.run_id)["run_id"])
    cfg, policy, desc = policies.get(cell.run_id)
    _check_task(cfg.env)
    d_s, d_a = desc["obs_size"], desc["action_size"]
    protagonist = Protagonist(d_s, d_a, cfg.policy_hidden_layer_sizes, cfg.value_hidden_layer_sizes)
    adv_net, adv_state = _adversary_for(cell, cfg, policies, d_s, d_a, protagonist)
    if adv_state is None:  # white-box: built from the victim inside the program
        adv_state = PlayerState({}, None, _identity_stats(d_s))
    prot_state = PlayerState(policy["protagonist"]["params"], None, policy["protagonist"]["stats"])
    return cell, cfg, protagonist, adv_net, prot_state, adv_state


def evaluate_dmc(registry, cell: EvalCell, log=print, *, policies: PolicyCache | None = None,
                 store: bool = True) -> list[float]:
    """Run `cell.episodes` episodes of the cell's run in dm_control; store the row; -> per-episode returns.

    A cell whose backend is still the default 'mjx' is run (and stored) as 'dm_control'.
    """
    from asabench import provenance

    policies = policies or PolicyCache(registry)
    cell, cfg, protagonist, adv_net, prot_state, adv_state = _prepare(registry, cell, policies)
    settings = parse_backend(cell.backend)
    stats: dict = {}
    returns = dmc_episode_returns(
        cfg.env, protagonist, adv_net, prot_state, adv_state, _key_for(cell.run_id, cell.episodes), cell.episodes,
        action_repeat=cfg.action_repeat, episode_length=cfg.episode_length, eta=cell.eta, kappa=cell.kappa,
        deterministic=cell.deterministic, mass_scale=cell.mass_scale, damping_scale=cell.damping_scale,
        settings=settings, stats=stats)
    returns = [float(x) for x in returns]
    if store:
        registry.put_evaluation({**cell.spec(), "returns": returns, "code_version": provenance.code_version(),
                                 "device": "cpu:dm_control"})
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


# -- verification against Playground ------------------------------------------------------------------

def _random_states(model, n: int, rng: np.random.Generator, vel_scale: float = 1.0):
    """[n, nq] qpos (joint ranges where limited, unit quaternions) and [n, nv] qvel."""
    import mujoco

    qpos = np.tile(np.array(model.qpos0), (n, 1))
    for j in range(model.njnt):
        adr, typ = model.jnt_qposadr[j], model.jnt_type[j]
        lo, hi = model.jnt_range[j]
        if typ == mujoco.mjtJoint.mjJNT_FREE:
            qpos[:, adr:adr + 3] += rng.uniform(-0.3, 0.3, (n, 3))
            q = rng.normal(size=(n, 4))
            qpos[:, adr + 3:adr + 7] = q / np.linalg.norm(q, axis=1, keepdims=True)
        elif typ == mujoco.mjtJoint.mjJNT_BALL:
            q = rng.normal(size=(n, 4))
            qpos[:, adr:adr + 4] = q / np.linalg.norm(q, axis=1, keepdims=True)
        elif model.jnt_limited[j]:
            qpos[:, adr] = rng.uniform(lo, hi, n)
        elif typ == mujoco.mjtJoint.mjJNT_HINGE:
            qpos[:, adr] = rng.uniform(-np.pi, np.pi, n)
        else:
            qpos[:, adr] += rng.uniform(-0.5, 0.5, n)
    qvel = vel_scale * rng.normal(size=(n, model.nv))
    return qpos, qvel


def _mocap_targets(pg_model, physics) -> np.ndarray:
    """Playground mocap positions that put each mocap body's geom/site where dm_control's is."""
    import mujoco

    out = np.array(pg_model.body_pos[pg_model.body_mocapid >= 0]) if pg_model.nmocap else np.zeros((0, 3))
    for b in range(pg_model.nbody):
        mid = pg_model.body_mocapid[b]
        if mid < 0:
            continue
        for kind, bodyid, xpos, local in ((mujoco.mjtObj.mjOBJ_GEOM, pg_model.geom_bodyid, "geom_xpos", pg_model.geom_pos),
                                          (mujoco.mjtObj.mjOBJ_SITE, pg_model.site_bodyid, "site_xpos", pg_model.site_pos)):
            ids = np.flatnonzero(bodyid == b)
            if len(ids):
                name = mujoco.mj_id2name(pg_model, kind, int(ids[0]))
                out[mid] = np.array(getattr(physics.named.data, xpos)[name]) - local[ids[0]]
                break
    return out


@functools.lru_cache(maxsize=None)
def _pg_forward_program(task: str):
    """jit(vmap): (qpos, qvel, ctrl, mocap_pos) -> (Playground obs, reward) after mjx.forward."""
    from mujoco import mjx

    from asabench import tasks

    env = tasks.load_env(task, "jax")
    data0 = mjx.make_data(env.mj_model, impl="jax")

    def one(qpos, qvel, ctrl, mocap):
        data = data0.replace(qpos=qpos, qvel=qvel, ctrl=ctrl, mocap_pos=mocap)
        data = mjx.forward(env.mjx_model, data)
        info = {"rng": jax.random.PRNGKey(0)}
        return env._get_obs(data, info), env._get_reward(data, ctrl, info, {})

    return jax.jit(jax.vmap(one))


@functools.lru_cache(maxsize=None)
def _pg_readout_program(task: str):
    """jit: mjx.Data (already forwarded) -> (Playground obs, reward)."""
    from asabench import tasks

    env = tasks.load_env(task, "jax")

    def one(data):
        info = {"rng": jax.random.PRNGKey(0)}
        return env._get_obs(data, info), env._get_reward(data, data.ctrl, info, {})

    return jax.jit(one)


def check_adapter(task: str, n_states: int = 16, seed: int = 0, settings: DMCSettings = DMCSettings(pgmodel=True),
                  vel_scale: float = 1.0, forward: str = "mjx") -> dict:
    """Same random qpos/qvel/ctrl in Playground and dm_control (``physics.forward()``).

    forward='mjx': Playground's side runs ``mjx.forward`` (engine and mapping under test);
    forward='c': Playground's `_get_obs` reads C MuJoCo's forward of its own model through
    ``mjx.put_data`` (the mapping alone: contact forces, e.g. finger's touch sensors, depend on
    the constraint solver and differ between MJX and C at the 1e-4 level).
    -> {'obs_err': max |adapted - Playground| per observation dimension, 'reward_err': max |dm_control
    reward - Playground reward|, 'dm_obs', 'pg_obs', 'dm_reward', 'pg_reward'}. With the default
    settings both sides use the same model, so only the observation mapping is under test.
    """
    from asabench import tasks

    _check_task(task)
    pg = tasks.load_env(task, "jax")
    env = make_env(task, settings, seed=seed)
    env.reset()
    physics = env.physics
    rng = np.random.default_rng(seed)
    qpos, qvel = _random_states(pg.mj_model, n_states, rng, vel_scale)
    ctrl = rng.uniform(-1, 1, (n_states, pg.mj_model.nu))
    mocap = _mocap_targets(pg.mj_model, physics)
    dm_obs, dm_rew = [], []
    for i in range(n_states):
        physics.data.qpos[:] = qpos[i]
        physics.data.qvel[:] = qvel[i]
        physics.data.ctrl[:] = ctrl[i]
        physics.forward()
        dm_obs.append(adapt_observation(task, env.task.get_observation(physics), physics))
        dm_rew.append(float(env.task.get_reward(physics)))
    if forward == "mjx":
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        pg_obs, pg_rew = _pg_forward_program(task)(f32(qpos), f32(qvel), f32(ctrl),
                                                   f32(np.broadcast_to(mocap, (n_states,) + mocap.shape)))
    elif forward == "c":
        import mujoco
        from mujoco import mjx

        data = mujoco.MjData(pg.mj_model)
        pg_obs, pg_rew, kept = [], [], []
        for i in range(n_states):
            data.qpos[:], data.qvel[:], data.ctrl[:] = qpos[i], qvel[i], ctrl[i]
            data.mocap_pos[:] = mocap
            mujoco.mj_forward(pg.mj_model, data)
            try:
                mdata = mjx.put_data(pg.mj_model, data, impl="jax")
            except ValueError:  # more contacts than MJX's fixed budget: not representable
                continue
            o, r = _pg_readout_program(task)(mdata)
            pg_obs.append(o)
            pg_rew.append(r)
            kept.append(i)
        dm_obs, dm_rew = [dm_obs[i] for i in kept], [dm_rew[i] for i in kept]
        if not kept:
            raise DMCError(f"{task}: no random state fits MJX's contact budget")
    else:
        raise DMCError(f"forward must be 'mjx' or 'c' (got {forward!r})")
    pg_obs, pg_rew = np.asarray(pg_obs, np.float64), np.asarray(pg_rew, np.float64)
    dm_obs, dm_rew = np.stack(dm_obs).astype(np.float64), np.asarray(dm_rew)
    if dm_obs.shape != pg_obs.shape:
        raise DMCError(f"{task}: adapted observation has shape {dm_obs.shape[1:]}, Playground's {pg_obs.shape[1:]}")
    return {"obs_err": np.abs(dm_obs - pg_obs).max(0), "reward_err": float(np.abs(dm_rew - pg_rew).max()),
            "dm_obs": dm_obs, "pg_obs": pg_obs, "dm_reward": dm_rew, "pg_reward": pg_rew}


@functools.lru_cache(maxsize=None)
def _pg_rollout_program(task: str):
    """jit: (key, actions [T, nu]) -> Playground's reset obs, qpos, qvel, then per-step obs and rewards."""
    from asabench import tasks

    pg = tasks.load_env(task, "jax")

    def rollout(key, actions):
        state = pg.reset(key)

        def body(s, a):
            n = pg.step(s, a)
            return n, (n.obs, n.reward)

        _, (obs, rew) = jax.lax.scan(body, state, actions)
        return state.obs, state.data.qpos, state.data.qvel, obs, rew

    return jax.jit(rollout)


def compare_trajectory(task: str, actions, settings: DMCSettings = DMCSettings(pgmodel=True), seed: int = 0) -> dict:
    """Step Playground (MJX) and dm_control from the same Playground reset with the same env actions.

    actions: [T, nu]. -> {'pg_obs', 'dm_obs' [T+1, d], 'pg_reward', 'dm_reward' [T]}.
    """
    _check_task(task)
    actions = np.asarray(actions, np.float32)
    key = jax.random.PRNGKey(seed)
    obs0, qpos0, qvel0, pg_obs, pg_rew = _pg_rollout_program(task)(key, jnp.asarray(actions))
    env = make_env(task, settings, seed=seed)
    env.reset()
    env._asabench_base = (np.array(env.physics.model.body_mass), np.array(env.physics.model.body_inertia),
                          np.array(env.physics.model.dof_damping))
    if task in PLAYGROUND_INIT and not settings.dminit:
        dm_first = reset_env(env, task, settings, key, seed)
    else:  # copy Playground's initial state
        with env.physics.reset_context():
            env.physics.data.qpos[:] = np.asarray(qpos0)
            env.physics.data.qvel[:] = np.asarray(qvel0)
        dm_first = adapt_observation(task, env.task.get_observation(env.physics), env.physics)
    dm_obs, dm_rew = [dm_first], []
    for a in actions:
        r, o, diverged = step_env(env, task, a.astype(np.float64), 1)
        if diverged:
            break
        dm_obs.append(o)
        dm_rew.append(r)
    return {"pg_obs": np.concatenate([np.asarray(obs0)[None], np.asarray(pg_obs)]).astype(np.float64),
            "dm_obs": np.stack(dm_obs).astype(np.float64), "pg_reward": np.asarray(pg_rew, np.float64),
            "dm_reward": np.asarray(dm_rew)}


# -- speed: MJX vs dm_control on this machine ----------------------------------------------------------

def speed_comparison(task: str, episodes: int = 8, episode_length: int = 1000, action_repeat: int | None = None,
                     hidden=(256, 256), seed: int = 0, settings: DMCSettings = DMCSettings(),
                     mjx_repeats: int = 1) -> dict:
    """Wall time of one clean evaluation of a fixed random-initialised policy, MJX vs dm_control.

    MJX: `evaluation.episode_returns` under jit; compile (lower + compile) timed apart from the
    run (the mean of `mjx_repeats` runs). dm_control: `dmc_episode_returns`; its "compile" is the
    environment creation plus the first (compiling) call of the action program, timed by a
    one-step warm-up evaluation (`envs_s` of it is creating the environments; dm_control is
    imported before timing). Returns seconds and env steps per second. Measure in a fresh
    process without JAX's persistent compilation cache for honest compile numbers.
    """
    from asabench import tasks
    from asabench.envs import TaskEnv
    from asabench.evaluation import episode_returns
    from asabench.normalizer import init_stats

    _check_task(task)
    if action_repeat is None:
        action_repeat = int(tasks.task_defaults(task).get("action_repeat", 1))
    d_s, d_a = tasks.dims(task)
    protagonist = Protagonist(d_s, d_a, tuple(hidden), tuple(hidden))
    adversary = Adversary("none", d_s, d_a)
    prot = PlayerState(protagonist.init(jax.random.PRNGKey(seed)), None, init_stats(d_s))
    adv = PlayerState({}, None, init_stats(d_s))
    key = jax.random.PRNGKey(seed + 1)
    steps = -(-episode_length // action_repeat) * action_repeat * episodes
    out: dict[str, Any] = {"task": task, "episodes": episodes, "episode_length": episode_length,
                           "action_repeat": action_repeat, "env_steps": steps, "backend": settings.backend,
                           "jax_device": str(jax.devices()[0])}

    t0 = time.perf_counter()
    env = TaskEnv(tasks.load_env(task, "jax"), action_repeat, episode_length)
    game = Game(env, protagonist, adversary, 0.0, 0.0)
    fn = jax.jit(lambda p, a, k: episode_returns(game, p, a, k, episodes))
    compiled = fn.lower(prot, adv, key).compile()
    t1 = time.perf_counter()
    runs = []
    for _ in range(max(1, mjx_repeats)):
        tr = time.perf_counter()
        mjx_returns = np.asarray(jax.block_until_ready(compiled(prot, adv, key)))
        runs.append(time.perf_counter() - tr)
    out["mjx"] = {"compile_s": t1 - t0, "run_s": float(np.mean(runs)), "total_s": t1 - t0 + runs[0],
                  "env_steps_per_s": steps / float(np.mean(runs)), "mean_return": float(mjx_returns.mean())}

    import dm_control.suite  # noqa: F401  (imported before timing, as MJX and Playground are)

    t0 = time.perf_counter()
    _POOL.get(task, settings, episodes)
    t_envs = time.perf_counter() - t0
    dmc_episode_returns(task, protagonist, adversary, prot, adv, key, episodes, action_repeat=action_repeat,
                        episode_length=action_repeat, settings=settings)  # compiles the action program
    t1 = time.perf_counter()
    st: dict = {}
    dm_returns = dmc_episode_returns(task, protagonist, adversary, prot, adv, key, episodes,
                                     action_repeat=action_repeat, episode_length=episode_length,
                                     settings=settings, stats=st)
    t2 = time.perf_counter()
    out["dm_control"] = {"compile_s": t1 - t0, "envs_s": t_envs, "run_s": t2 - t1, "total_s": t2 - t0,
                         "env_steps_per_s": steps / (t2 - t1), "policy_s": st["policy_s"], "reset_s": st["reset_s"],
                         "mean_return": float(np.mean(dm_returns))}
    out["speedup_run"] = out["mjx"]["run_s"] / out["dm_control"]["run_s"]
    out["speedup_total"] = out["mjx"]["total_s"] / out["dm_control"]["total_s"]
    return out
