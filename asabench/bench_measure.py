"""How one row of the speed benchmark is measured (the harness is `asabench.bench`).

The configs of the two scales, the compile monitor and persistent-cache helpers, and one
function per kind of row: the raw MJX floor, brax's PPO, our `Trainer.iterate` (any method, K
vmapped seeds), the Figure-4 evaluation grid, and the fresh-process cache probe. Each returns a
dict of the row's columns; none writes files.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np


PAPER_TASKS = ("PendulumSwingup", "CheetahRun", "FingerSpin")
ALL_METHODS = ("ppo", "nr", "atla", "nhybrid", "asa")
ALL_PARTS = ("floor", "brax", "ours", "seeds", "eval", "cache", "interleaved")
DEFAULT_CACHE_DIR = "~/.cache/asabench/jax"
BUDGET = 0.05

SCALES: dict[str, dict[str, Any]] = {
    # The paper's Table 1. At this scale a task's own defaults (tasks.TASK_DEFAULTS, e.g.
    # PendulumSwingup's num_updates_per_batch=8 and action_repeat=4) win over these values, so the
    # benchmark measures the configuration that the paper trains.
    "paper": {"num_envs": 2048, "batch_size": 1024, "unroll_length": 25, "num_minibatches": 32,
              "num_updates_per_batch": 4},
    # Tiny: finishes on a 2-core CPU. These values win over the task defaults.
    "cpu": {"num_envs": 32, "batch_size": 32, "num_minibatches": 4, "unroll_length": 10,
            "episode_length": 100, "num_updates_per_batch": 2},
}

# Per-scale measurement effort: timed iterations (at least `min_iters`, and at least `min_seconds`
# in all, at most `max_iters`), brax epochs (the first holds the compile), training steps per
# brax epoch, floor scans of 100 steps, and the `interleaved` rows' rounds and seconds per method
# per round.
EFFORT: dict[str, dict[str, Any]] = {
    "paper": {"min_iters": 2, "min_seconds": 3.0, "max_iters": 30, "brax_epochs": 3,
              "brax_steps_per_epoch": 1, "floor_scan": 100, "floor_min_seconds": 2.0,
              "rounds": 5, "round_seconds": 2.0},
    "cpu": {"min_iters": 2, "min_seconds": 0.5, "max_iters": 10, "brax_epochs": 3,
            "brax_steps_per_epoch": 2, "floor_scan": 100, "floor_min_seconds": 0.5,
            "rounds": 5, "round_seconds": 3.0},
}


def method_budgets(method: str, budget: float = BUDGET) -> dict[str, float]:
    """eta/kappa for a method in the speed runs: nr gets eta only, atla kappa only, ppo neither."""
    from asabench.methods import get_method

    m = get_method(method)
    return {"eta": budget if m.perturbs_action else 0.0,
            "kappa": budget if m.perturbs_observation else 0.0}


def bench_config(task: str, method: str, scale: str, overrides: dict[str, Any] | None = None):
    """The TrainConfig a row is measured with (scale values, task defaults, then `overrides`)."""
    from asabench import config, tasks

    if scale not in SCALES:
        raise config.ConfigError(f"unknown scale '{scale}'; valid: {', '.join(SCALES)}")
    values: dict[str, Any] = dict(SCALES[scale])
    if scale == "paper":
        for key in tasks.task_defaults(task):
            values.pop(key, None)
    values.update(env=task, method=method, **method_budgets(method))
    values.update(overrides or {})
    return config.resolve(values)


# -- small helpers -------------------------------------------------------------------------------

def _now() -> str:
    return _dt.datetime.now().strftime("%H:%M:%S")


def _block(x):
    import jax

    return jax.block_until_ready(x)


def init_states(trainer, seeds: int):
    """Initial training states of seeds 0..seeds-1, stacked on the seed axis.

    Built one seed at a time with the single-seed `init_seeds` program, so the x2, x5 and eval
    rows of a task reuse the program its x1 row compiled (CheetahRun's init, with its 200-step
    settling reset, takes tens of seconds to compile) instead of one program per K.
    The timed program is the K-seed `iterate` either way.
    """
    import jax
    import jax.numpy as jnp

    from asabench.trainer import seed_keys

    states = [trainer.init_seeds(seed_keys([s])) for s in range(seeds)]
    return _block(states[0] if seeds == 1 else jax.tree.map(lambda *x: jnp.concatenate(x), *states))


def _peak_mib() -> float:
    import jax

    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # noqa: BLE001 - some backends raise, CPU returns None
        stats = None
    if not stats or "peak_bytes_in_use" not in stats:
        return float("nan")
    return stats["peak_bytes_in_use"] / 2**20


def _program_mib(compiled) -> float:
    """Argument + output + temporary buffers of one compiled program, less donated aliases."""
    try:
        m = compiled.memory_analysis()
        if m is None:
            return float("nan")
        total = m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes - m.alias_size_in_bytes
        return total / 2**20
    except Exception:  # noqa: BLE001
        return float("nan")


class CompileMonitor:
    """Collects JAX's compile events (jax.monitoring) while active.

    backend_s: XLA compile seconds (summed over programs; not nested, unlike trace events);
    hits / requests: persistent-cache hits and lookups. `cache` is 'hit' when every lookup hit,
    'miss' when none did, 'mixed' otherwise, '' when the persistent cache was not consulted;
    ', autotune warm' follows a miss or mix when the autotuning cache was not empty and did not
    grow, ', autotune partly warm' when it grew (some fusions were autotuned afresh).
    autotune_before / autotune_after: files in XLA's per-fusion autotuning cache, which JAX keeps
    inside the persistent cache directory (None without one). On a GPU a program that misses the
    persistent cache still skips autotuning every fusion an earlier program autotuned, so a
    'miss' with a non-empty autotuning cache is not a cold compile (benchmarks/README.md, run J).
    Nor, strictly, is any program after the first of a process: XLA keeps autotuning results in
    memory too, which no file count sees.
    """

    BACKEND = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.backend_s = 0.0
        self.programs = 0
        self.hits = 0
        self.requests = 0
        self.saved_s = 0.0
        self.autotune_before: int | None = None
        self.autotune_after: int | None = None

    def _duration(self, event, duration, **kw):
        if event == self.BACKEND:
            self.backend_s += duration
            self.programs += 1
        elif event == "/jax/compilation_cache/compile_time_saved_sec":
            self.saved_s += duration

    def _event(self, event, **kw):
        if event == "/jax/compilation_cache/cache_hits":
            self.hits += 1
        elif event == "/jax/compilation_cache/compile_requests_use_cache":
            self.requests += 1

    def __enter__(self):
        import jax.monitoring as mon

        self.autotune_before = autotune_cache_files()
        mon.register_event_duration_secs_listener(self._duration)
        mon.register_event_listener(self._event)
        return self

    def __exit__(self, *exc):
        import jax.monitoring as mon

        with contextlib.suppress(Exception):
            mon.unregister_event_duration_listener(self._duration)
        with contextlib.suppress(Exception):
            mon.unregister_event_listener(self._event)
        self.autotune_after = autotune_cache_files()
        return False

    @property
    def cache(self) -> str:
        if self.requests == 0 or current_cache_dir() is None:
            return ""
        if self.hits == self.requests:
            return "hit"
        out = "miss" if self.hits == 0 else f"mixed {self.hits}/{self.requests}"
        if not self.autotune_before:
            return out
        # XLA writes a file for each fusion it had to autotune: growth means part of the row was cold
        grew = isinstance(self.autotune_after, int) and self.autotune_after > self.autotune_before
        return out + (", autotune partly warm" if grew else ", autotune warm")

    def describe(self) -> str:
        out = f"XLA compile {self.backend_s:.1f}s over {self.programs} program(s)"
        if self.requests:
            out += f"; persistent cache {self.hits}/{self.requests} hits"
            if self.saved_s > 0.05:
                out += f" (saved {self.saved_s:.1f}s)"
        before, after = self.autotune_before, self.autotune_after
        if isinstance(before, int) and isinstance(after, int) and (before or after):
            out += f"; XLA autotuning cache {before} -> {after} file(s)"
        return out


_CACHE_KEYS = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
               "jax_persistent_cache_min_entry_size_bytes")


def _reset_persistent_cache() -> None:
    try:
        from jax._src import compilation_cache as _cc

        _cc.reset_cache()
    except Exception:  # noqa: BLE001 - private API; without it the first directory used wins
        pass


AUTOTUNE_CACHE = "xla_gpu_per_fusion_autotune_cache_dir"


def autotune_cache_files() -> int | None:
    """Files in the persistent cache's XLA autotuning subdirectory; None when JAX keeps none.

    Only a GPU backend autotunes: a CPU process sharing a cache directory with GPU runs (one home
    directory) would otherwise call its compiles warm.
    """
    import jax

    d = current_cache_dir()
    flags = str(getattr(jax.config, "jax_persistent_cache_enable_xla_caches", ""))
    if d is None or not (flags == "all" or AUTOTUNE_CACHE in flags):
        return None
    if not getattr(jax.config, "jax_enable_compilation_cache", True) or jax.default_backend() != "gpu":
        return None
    sub = d / AUTOTUNE_CACHE
    try:
        return sum(1 for f in sub.rglob("*") if f.is_file()) if sub.is_dir() else 0
    except OSError:  # a directory another process is writing; the count is advisory
        return None


def current_cache_dir() -> Path | None:
    import jax

    d = jax.config.jax_compilation_cache_dir
    return Path(d) if d else None


def enable_compilation_cache(cache_dir: str | Path | None) -> Path | None:
    """Point JAX's persistent compilation cache at `cache_dir`, caching every program.

    None leaves JAX's settings as they are (and returns the directory already configured, if
    any). The cache is re-initialised so the directory applies even when something was compiled
    earlier in this process.
    """
    import jax

    if cache_dir is None:
        return current_cache_dir()
    path = Path(cache_dir).expanduser().resolve()
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    _reset_persistent_cache()
    return path


@contextlib.contextmanager
def compilation_cache(cache_dir: str | Path | None):
    """`enable_compilation_cache` for the duration of a block; JAX's previous settings come back."""
    import jax

    old = {k: getattr(jax.config, k) for k in _CACHE_KEYS}
    path = enable_compilation_cache(cache_dir)
    try:
        yield path
    finally:
        if cache_dir is not None:
            for k, v in old.items():
                jax.config.update(k, v)
            _reset_persistent_cache()


def _timed_loop(step: Callable[[Any, int], Any], state, min_iters: int, min_seconds: float,
                max_iters: int, start: int = 0):
    """Run `state = step(state, i)` until both minima are reached (or `max_iters`). -> (state, times)."""
    times: list[float] = []
    i = start
    while True:
        t = time.perf_counter()
        state = _block(step(state, i))
        times.append(time.perf_counter() - t)
        i += 1
        if len(times) >= max_iters or (len(times) >= min_iters and sum(times) >= min_seconds):
            return state, times


@contextlib.contextmanager
def brax_jax_shim(axis_name: str = "i"):
    """Make brax 0.14.2's PPO run on jax >= 0.10, where `jax.device_put_replicated` is gone.

    brax calls ``jax.device_put_replicated(training_state, jax.local_devices()[:n])`` once and then
    feeds the result to ``jax.pmap``. The replacement stacks each leaf n times and shards the new
    leading axis over the n devices, which is what the original did. Restored on exit.
    """
    import jax
    import jax.numpy as jnp
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    missing = object()
    old = jax.__dict__.get("device_put_replicated", missing)

    def device_put_replicated(x, devices):
        devices = list(devices)
        # The mesh axis must be brax's pmap axis name (`_PMAP_AXIS_NAME`, 'i'): pmap returns arrays
        # sharded over a mesh axis of that name, so with any other name the second epoch sees a new
        # input sharding and recompiles the whole training epoch.
        sharding = NamedSharding(Mesh(np.array(devices), (axis_name,)), PartitionSpec(axis_name))

        def rep(a):
            a = jnp.asarray(a)
            return jax.device_put(jnp.broadcast_to(a[None], (len(devices),) + a.shape), sharding)

        return jax.tree_util.tree_map(rep, x)

    jax.device_put_replicated = device_put_replicated
    try:
        yield
    finally:
        if old is missing:
            with contextlib.suppress(AttributeError):
                del jax.device_put_replicated
        else:
            jax.device_put_replicated = old


# -- the measurements ----------------------------------------------------------------------------

def measure_floor(task: str, cfg, effort: dict[str, Any]) -> dict[str, Any]:
    """Raw MJX env.step throughput under uniform random actions (no policy, no wrapper)."""
    import jax

    from asabench import tasks

    env = tasks.load_env(task, cfg.impl)
    n, length = cfg.num_envs, int(effort["floor_scan"])
    act = int(env.action_size)

    def rollout(state, key):
        def step(s, k):
            a = jax.random.uniform(k, (n, act), minval=-1.0, maxval=1.0)
            return jax.vmap(env.step)(s, a), None

        state, _ = jax.lax.scan(step, state, jax.random.split(key, length))
        return state

    reset = jax.jit(jax.vmap(env.reset))
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    with CompileMonitor() as mon:
        t0 = time.perf_counter()
        reset_c = reset.lower(keys).compile()
        state = _block(reset_c(keys))
        t1 = time.perf_counter()
        roll_c = jax.jit(rollout, donate_argnums=0).lower(state, jax.random.PRNGKey(1)).compile()
        t2 = time.perf_counter()
    t = time.perf_counter()
    state = _block(roll_c(state, jax.random.PRNGKey(2)))
    first = time.perf_counter() - t
    state, times = _timed_loop(lambda s, i: roll_c(s, jax.random.PRNGKey(3 + i)), state,
                               effort["min_iters"], effort["floor_min_seconds"], 4 * effort["max_iters"])
    steps = n * length * len(times)
    return {"env_steps_per_s": steps / sum(times), "compile_s": t2 - t0,
            "first_call_s": first, "measured_s": sum(times), "iterations": len(times), "env_steps": steps,
            "peak_mem_mib": _peak_mib(), "program_mem_mib": _program_mib(roll_c), "cache": mon.cache,
            "notes": f"scan of {length} steps; compile = reset ({t1 - t0:.1f}s) + scan; {mon.describe()}"}


def measure_brax(task: str, cfg, effort: dict[str, Any]) -> dict[str, Any]:
    """brax PPO (0.14.2) with our hyperparameters; env steps/s excluding compilation."""
    import functools

    import flax.linen as nn
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo_train
    from mujoco_playground import wrapper

    from asabench import tasks

    env = tasks.load_env(task, cfg.impl)
    epochs = int(effort["brax_epochs"])
    per_epoch = int(effort["brax_steps_per_epoch"])
    steps_per_training_step = cfg.batch_size * cfg.unroll_length * cfg.num_minibatches * cfg.action_repeat
    num_timesteps = epochs * per_epoch * steps_per_training_step
    calls: list[tuple[float, int, float]] = []

    def progress(step, metrics):
        calls.append((time.perf_counter(), int(step), float(metrics.get("training/sps", float("nan")))))

    network_factory = functools.partial(
        ppo_networks.make_ppo_networks,
        policy_hidden_layer_sizes=tuple(cfg.policy_hidden_layer_sizes),
        value_hidden_layer_sizes=tuple(cfg.value_hidden_layer_sizes),
        activation=nn.tanh)
    t0 = time.perf_counter()
    with brax_jax_shim(getattr(ppo_train, "_PMAP_AXIS_NAME", "i")), CompileMonitor() as mon:
        ppo_train.train(
            environment=env, num_timesteps=num_timesteps, wrap_env_fn=wrapper.wrap_for_brax_training,
            num_envs=cfg.num_envs, episode_length=cfg.episode_length, action_repeat=cfg.action_repeat,
            learning_rate=cfg.learning_rate, entropy_cost=cfg.entropy_cost, discounting=cfg.discounting,
            unroll_length=cfg.unroll_length, batch_size=cfg.batch_size, num_minibatches=cfg.num_minibatches,
            num_updates_per_batch=cfg.num_updates_per_batch, normalize_observations=cfg.normalize_observations,
            reward_scaling=cfg.reward_scaling, clipping_epsilon=cfg.clipping_epsilon,
            gae_lambda=cfg.gae_lambda, max_grad_norm=cfg.max_grad_norm, vf_loss_coefficient=cfg.vf_cost,
            normalize_advantage=cfg.normalize_advantage, network_factory=network_factory, seed=0,
            num_evals=epochs + 1, run_evals=False, num_eval_envs=16, progress_fn=progress)
    total = time.perf_counter() - t0
    if len(calls) < 2:
        raise RuntimeError(f"brax called progress_fn {len(calls)} times; need 2 or more")
    steps_per_epoch = per_epoch * steps_per_training_step
    if not all(math.isfinite(sps) and sps > 0 for _, _, sps in calls):
        raise RuntimeError("brax's metrics lack training/sps; cannot time its epochs")
    epoch_s = [steps_per_epoch / sps for _, _, sps in calls]  # brax's own timing of each epoch
    steady = epoch_s[1:]
    (t_first, s_first, _), (t_last, s_last, _) = calls[0], calls[-1]
    stamp_sps = (s_last - s_first) / (t_last - t_first)
    return {"env_steps_per_s": steps_per_epoch * len(steady) / sum(steady),
            "compile_s": _one_time_cost(epoch_s[0], float(np.median(steady))), "first_call_s": calls[0][0] - t0,
            "measured_s": sum(steady), "iterations": len(steady) * per_epoch,
            "env_steps": steps_per_epoch * len(steady), "peak_mem_mib": _peak_mib(),
            "program_mem_mib": float("nan"), "cache": mon.cache,
            "notes": (f"steps/s from brax's training/sps of epochs 2..{len(calls)} "
                      f"({', '.join(f'{steps_per_epoch / e:,.0f}' for e in epoch_s)} per epoch); "
                      f"progress_fn timestamps give {stamp_sps:,.0f} (adds brax's per-epoch host work); "
                      f"compile = first epoch minus a steady one; {mon.describe()}; "
                      f"{per_epoch} training step(s)/epoch, total {total:.1f}s")}


class _Programs:
    """Trainers and their compiled `iterate` programs, shared between rows of one task."""

    def __init__(self):
        self.trainers: dict[tuple, Any] = {}

    def trainer(self, cfg):
        from asabench.trainer import make_train

        key = (cfg.env, cfg.method, cfg.hash())
        if key not in self.trainers:
            self.trainers[key] = make_train(cfg)
        return self.trainers[key]


def _one_time_cost(first_call_s: float, steady_call_s: float) -> float:
    """What the first call costs beyond a steady one. Floored at 0: with the program loaded from
    the persistent cache the difference is timing noise and can come out a fraction of a
    millisecond negative, which a table would print as a negative compile time; first_call_s is
    stored beside it unchanged."""
    return max(0.0, first_call_s - steady_call_s)


def measure_ours(programs: _Programs, cfg, seeds: int, effort: dict[str, Any]) -> dict[str, Any]:
    """Compile time, steady env steps/s and memory of `Trainer.iterate` for `seeds` vmapped seeds.

    compile_s is the first call's wall time (trace, lower, XLA compile or cache load, and one
    execution) minus the median steady iteration: the cost a training run pays once.
    """
    trainer = programs.trainer(cfg)
    state = init_states(trainer, seeds)
    with CompileMonitor() as mon:
        t = time.perf_counter()
        state, _ = _block(trainer.iterate(state, trainer.phase(0)))
        first = time.perf_counter() - t

    def step(s, i):
        return trainer.iterate(s, trainer.phase(i))[0]

    with CompileMonitor() as timed:  # a compile here would be counted as training time
        state, times = _timed_loop(step, state, effort["min_iters"], effort["min_seconds"], effort["max_iters"], start=1)
    if timed.programs:
        raise RuntimeError(f"{timed.programs} program(s) compiled during the timed iterations "
                           f"({timed.backend_s:.1f}s): the carried state changes type between calls")
    steps = cfg.env_steps_per_iteration * seeds * len(times)
    del state
    per_iter = float(np.median(times))
    return {"env_steps_per_s": steps / sum(times), "compile_s": _one_time_cost(first, per_iter),
            "first_call_s": first, "measured_s": sum(times), "iterations": len(times), "env_steps": steps,
            "peak_mem_mib": _peak_mib(), "program_mem_mib": float("nan"), "cache": mon.cache,
            "notes": (f"eta={cfg.eta} kappa={cfg.kappa}; {cfg.env_steps_per_iteration:,} env steps/iteration/seed; "
                      f"{per_iter:.3f}s/iteration; {mon.describe()}")}


def measure_interleaved(programs: _Programs, cfgs: dict[str, Any], effort: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Every method's one-seed `iterate`, timed round-robin: -> {method: row}.

    The `ours` rows are timed one after another, so a machine whose speed drifts over minutes
    (a shared CPU; a GPU whose clocks settle) moves their ratio by more than the effect measured.
    Here each program is compiled and warmed first; then round r times each method for
    `round_seconds`, in turn, odd rounds in reverse order, so drift hits every method alike.
    A row's env_steps_per_s is its median over the rounds, and `round_sps` keeps every round's
    rate, from which `_add_ratios` takes vs_ppo as the median of per-round ratios.
    """
    live = {}
    with CompileMonitor() as mon:
        for m, cfg in cfgs.items():
            trainer = programs.trainer(cfg)
            state, _ = _block(trainer.iterate(init_states(trainer, 1), trainer.phase(0)))
            live[m] = [trainer, state, 1]
    rounds, seconds = int(effort["rounds"]), float(effort["round_seconds"])
    rates: dict[str, list[float]] = {m: [] for m in cfgs}
    spent, iters = dict.fromkeys(cfgs, 0.0), dict.fromkeys(cfgs, 0)
    order = list(cfgs)
    with CompileMonitor() as timed:
        for r in range(rounds):
            for m in (order if r % 2 == 0 else order[::-1]):
                trainer, state, i = live[m]
                state, times = _timed_loop(lambda s, j, t=trainer: t.iterate(s, t.phase(j))[0], state,
                                           1, seconds, 10**9, start=i)
                n, dt = len(times), sum(times)
                spent[m], iters[m] = spent[m] + dt, iters[m] + n
                # Rounded as stored in the CSV, so that a ratio recomputed from the file matches.
                rates[m].append(round(cfgs[m].env_steps_per_iteration * n / dt, 1))
                live[m][1:] = [state, i + n]
    if timed.programs:
        raise RuntimeError(f"{timed.programs} program(s) compiled during the timed rounds: "
                           "the carried state changes type between calls")
    live.clear()
    out = {}
    for m, v in rates.items():
        out[m] = {"env_steps_per_s": float(np.median(v)), "compile_s": float("nan"),
                  "measured_s": spent[m], "iterations": iters[m],
                  "env_steps": iters[m] * cfgs[m].env_steps_per_iteration, "peak_mem_mib": _peak_mib(), "program_mem_mib": float("nan"),
                  "cache": mon.cache, "round_sps": ";".join(f"{x:.1f}" for x in v),
                  "notes": (f"median of {rounds} interleaved rounds of {seconds:g}s (odd rounds reversed), "
                            f"min..max {min(v):,.0f}..{max(v):,.0f}; "
                            + (f"warm-up {mon.describe()}" if mon.programs else "programs already compiled"))}
    return out


def measure_eval_grid(programs: _Programs, cfg, grid_size: int, episodes: int, seeds: int) -> dict[str, Any]:
    """Figure-4-like grid: grid_size^2 (eta, kappa) cells x seeds x episodes, run by the programs
    `asabench eval` runs (`evaluation.grid_executables`: the reset and the rollout, compiled
    together)."""
    import jax
    import jax.numpy as jnp

    from asabench import evaluation
    from asabench.ppo import PlayerState
    from asabench.trainer import seed_keys

    trainer = programs.trainer(cfg)
    # The players alone: the training init would compile the environment's reset once more
    # before the grid's own reset program (CheetahRun's settles for 200 physics steps).
    protagonist, adversary = _block(trainer.init_players_seeds(seed_keys(range(seeds))))
    cells = grid_size**2 * seeds  # budget-major: cell b * seeds + s is seed s at budget b
    per_cell = lambda x: jnp.tile(x, (grid_size**2,) + (1,) * (x.ndim - 1))  # noqa: E731
    policy = lambda p: jax.tree_util.tree_map(per_cell, PlayerState(p.params, None, p.stats))  # noqa: E731
    values = jnp.linspace(0.05, 0.25, grid_size)
    etas, kappas = (jnp.repeat(g.reshape(-1), seeds) for g in jnp.meshgrid(values, values, indexing="ij"))
    ones = jnp.ones(cells, jnp.float32)
    game = trainer.game
    key = evaluation.GridKey(cfg.env, cfg.impl, cfg.action_repeat, cfg.episode_length, game.protagonist,
                             game.adversary, episodes, True)
    rollout_args = (policy(protagonist), policy(adversary), etas, kappas, ones, ones)
    reset_args = lambda k: (ones, ones, per_cell(jax.random.split(jax.random.PRNGKey(k), seeds)))  # noqa: E731
    with CompileMonitor() as mon:
        t0 = time.perf_counter()
        [compiled] = evaluation.grid_executables([(key, reset_args(7), rollout_args)], log=lambda *_: None)
        t1 = time.perf_counter()
    out = np.asarray(_block(evaluation.run_grid(compiled, reset_args(7), rollout_args)[0]))
    t2 = time.perf_counter()
    _block(evaluation.run_grid(compiled, reset_args(8), rollout_args))
    t3 = time.perf_counter()
    if out.shape != (cells, episodes) or not np.all(np.isfinite(out)):
        raise RuntimeError(f"grid returned shape {out.shape}, finite={np.all(np.isfinite(out))}")
    steps = cells * episodes * trainer.env.episode_steps * cfg.action_repeat
    return {"env_steps_per_s": steps / (t3 - t2), "compile_s": t1 - t0,
            "first_call_s": t2 - t0, "measured_s": t3 - t2, "iterations": 1, "env_steps": steps,
            "peak_mem_mib": _peak_mib(), "program_mem_mib": _program_mib(compiled[1]),
            "cache": mon.cache,
            "notes": (f"{grid_size}x{grid_size} budgets x {seeds} seeds x {episodes} episodes x "
                      f"{trainer.env.episode_steps} agent steps; reset and rollout programs compiled together; "
                      f"wall incl. compile {t2 - t0:.1f}s, excl. compile {t3 - t2:.1f}s")}


def probe_compile(task: str, method: str, scale: str, seeds: int, cache_dir: str | None,
                  overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Build one `iterate` program from nothing (the body of the `probe` subprocess)."""
    t_start = time.perf_counter()
    if cache_dir:
        enable_compilation_cache(cache_dir)
    from asabench.trainer import make_train

    cfg = bench_config(task, method, scale, overrides)
    _set_precision(cfg)
    trainer = make_train(cfg)
    state = init_states(trainer, seeds)
    t_ready = time.perf_counter()
    with CompileMonitor() as mon:
        t0 = time.perf_counter()
        state, _ = _block(trainer.iterate(state, trainer.phase(0)))
        t1 = time.perf_counter()
    state, _ = _block(trainer.iterate(state, trainer.phase(1)))
    t2 = time.perf_counter()
    return {"compile_s": _one_time_cost(t1 - t0, t2 - t1), "first_call_s": t1 - t0, "xla_compile_s": mon.backend_s,
            "setup_s": t_ready - t_start, "cache": mon.cache, "describe": mon.describe()}


def measure_cache_probe(task: str, method: str, scale: str, cache_dir: Path | None,
                        overrides: dict[str, Any] | None, timeout_s: float = 600) -> dict[str, Any]:
    """Run `probe_compile` in a fresh Python process sharing the persistent cache directory."""
    if cache_dir is None:
        raise RuntimeError("no persistent cache directory (cache_dir=None)")
    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    # The parent may hold most of the GPU's memory (preallocation); the probe only compiles.
    env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
    cmd = [sys.executable, "-m", "asabench.bench", "probe", "--task", task, "--method", method,
           "--scale", scale, "--seeds", "1", "--cache-dir", str(cache_dir),
           "--overrides", json.dumps(overrides or {})]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout_s)
    wall = time.perf_counter() - t0
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("PROBE ")]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
        raise RuntimeError(f"probe exited {proc.returncode}: {' | '.join(tail)}")
    r = json.loads(lines[-1][len("PROBE "):])
    return {"compile_s": r["compile_s"], "first_call_s": r["first_call_s"],
            "measured_s": wall, "cache": r["cache"],
            "notes": (f"fresh process, same cache dir; {r['describe']}; process wall {wall:.1f}s "
                      f"(setup {r['setup_s']:.1f}s)")}


def _set_precision(cfg) -> None:
    import jax

    jax.config.update("jax_default_matmul_precision", cfg.matmul_precision)
