"""Checks of the dm_control backend against Playground, and its speed on this machine.

`check_adapter` puts the same random state in both simulators and compares observations and
rewards; `compare_trajectory` steps both from the same reset with the same actions;
`speed_comparison` times one clean evaluation in MJX and in dm_control. They live apart from
`dmc_backend` because evaluation never needs them: tests and the benchmark notes do.
"""

from __future__ import annotations

import functools
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from asabench.dmc_backend import (DMCError, DMCSettings, PLAYGROUND_INIT, _POOL, _check_task, adapt_observation, dmc_episode_returns, make_env, reset_env, step_env)
from asabench.networks import Adversary, Protagonist
from asabench.ppo import PlayerState
from asabench.rollout import Game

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
