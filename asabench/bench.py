"""Speed harness: raw MJX throughput, brax PPO, our methods, vmapped seeds, the evaluation grid.

`run_bench` measures, for every task, these rows (see benchmarks/README.md for what each means):

- ``floor``: vmapped Playground ``env.step`` (impl='jax') under uniform random actions in a
  ``lax.scan`` of 100 steps, ``num_envs`` environments. Env steps/s after compilation.
- ``brax``: ``brax.training.agents.ppo.train`` with the same hyperparameters, on the Playground env
  wrapped by ``mujoco_playground.wrapper.wrap_for_brax_training``. Evaluations are switched off
  (``run_evals=False``), so ``progress_fn`` is called after every training epoch with brax's own
  ``training/sps`` (the blocked wall time of that epoch's compiled program). Steps/s is taken
  over epochs 2..N (the first holds the compilation); the rate from the progress_fn timestamps,
  which also counts brax's host work between epochs, goes in the notes.
- ``ours``: for each method, the compile time of ``Trainer.iterate`` (its first call, including
  tracing, less one steady iteration), then steady-state env steps/s over several iterations, and
  the device's peak memory.
- ``seeds``: the same program vmapped over K seeds: aggregate env steps/s.
- ``eval``: one Figure-4-like grid (budgets x seeds x episodes, full episodes) as one jitted program:
  wall-clock with and without compilation.
- ``cache``: a fresh subprocess builds one ``iterate`` program again with the same persistent
  compilation cache directory: its compile time is what a second run of the same config pays.

Every row is measured inside its own ``try``: a failure records its error text in the row and the
run goes on. The Markdown table and a CSV are rewritten after every row, so a run cut short still
leaves its results.

Command line (what tools/gpu_bench.sh calls; the project CLI calls `bench_command`):

    python -m asabench.bench run --tasks CheetahRun --scale paper --out-dir benchmarks/results
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime as _dt
import json
import math
import os
import re
import shlex
import subprocess
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

PAPER_TASKS = ("PendulumSwingup", "CheetahRun", "FingerSpin")
ALL_METHODS = ("ppo", "nr", "atla", "nhybrid", "asa")
ALL_PARTS = ("floor", "brax", "ours", "seeds", "eval", "cache")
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
# brax epoch, floor scans of 100 steps.
EFFORT: dict[str, dict[str, Any]] = {
    "paper": {"min_iters": 2, "min_seconds": 3.0, "max_iters": 30, "brax_epochs": 3,
              "brax_steps_per_epoch": 1, "floor_scan": 100, "floor_min_seconds": 2.0},
    "cpu": {"min_iters": 2, "min_seconds": 0.5, "max_iters": 10, "brax_epochs": 3,
            "brax_steps_per_epoch": 2, "floor_scan": 100, "floor_min_seconds": 0.5},
}

COLUMNS = ["task", "row", "part", "method", "seeds", "num_envs", "env_steps_per_s", "compile_s",
           "first_call_s", "measured_s", "iterations", "env_steps", "peak_mem_mib",
           "program_mem_mib", "cache", "vs_brax", "vs_ppo", "vs_floor", "vs_1seed", "notes", "error"]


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
    'miss' when none did, 'mixed' otherwise, '' when the persistent cache was not consulted.
    """

    BACKEND = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.backend_s = 0.0
        self.programs = 0
        self.hits = 0
        self.requests = 0
        self.saved_s = 0.0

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

        mon.register_event_duration_secs_listener(self._duration)
        mon.register_event_listener(self._event)
        return self

    def __exit__(self, *exc):
        import jax.monitoring as mon

        with contextlib.suppress(Exception):
            mon.unregister_event_duration_listener(self._duration)
        with contextlib.suppress(Exception):
            mon.unregister_event_listener(self._event)
        return False

    @property
    def cache(self) -> str:
        if self.requests == 0 or current_cache_dir() is None:
            return ""
        if self.hits == self.requests:
            return "hit"
        return "miss" if self.hits == 0 else f"mixed {self.hits}/{self.requests}"

    def describe(self) -> str:
        out = f"XLA compile {self.backend_s:.1f}s over {self.programs} program(s)"
        if self.requests:
            out += f"; persistent cache {self.hits}/{self.requests} hits"
            if self.saved_s > 0.05:
                out += f" (saved {self.saved_s:.1f}s)"
        return out


_CACHE_KEYS = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
               "jax_persistent_cache_min_entry_size_bytes")


def _reset_persistent_cache() -> None:
    try:
        from jax._src import compilation_cache as _cc

        _cc.reset_cache()
    except Exception:  # noqa: BLE001 - private API; without it the first directory used wins
        pass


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
    import jax.numpy as jnp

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
            "compile_s": epoch_s[0] - float(np.median(steady)), "first_call_s": calls[0][0] - t0,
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


def measure_ours(programs: _Programs, cfg, seeds: int, effort: dict[str, Any]) -> dict[str, Any]:
    """Compile time, steady env steps/s and memory of `Trainer.iterate` for `seeds` vmapped seeds.

    compile_s is the first call's wall time (trace, lower, XLA compile or cache load, and one
    execution) minus the median steady iteration: the cost a training run pays once.
    """
    from asabench.trainer import seed_keys

    trainer = programs.trainer(cfg)
    state = _block(trainer.init_seeds(seed_keys(range(seeds))))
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
    return {"env_steps_per_s": steps / sum(times), "compile_s": first - per_iter,
            "first_call_s": first, "measured_s": sum(times), "iterations": len(times), "env_steps": steps,
            "peak_mem_mib": _peak_mib(), "program_mem_mib": float("nan"), "cache": mon.cache,
            "notes": (f"eta={cfg.eta} kappa={cfg.kappa}; {cfg.env_steps_per_iteration:,} env steps/iteration/seed; "
                      f"{per_iter:.3f}s/iteration; {mon.describe()}")}


def measure_eval_grid(programs: _Programs, cfg, grid_size: int, episodes: int, seeds: int) -> dict[str, Any]:
    """Figure-4-like grid: grid_size^2 (eta, kappa) cells x seeds x episodes in one program."""
    import jax
    import jax.numpy as jnp

    from asabench import evaluation
    from asabench.trainer import seed_keys

    trainer = programs.trainer(cfg)
    states = _block(trainer.init_seeds(seed_keys(range(seeds))))
    values = jnp.linspace(0.05, 0.25, grid_size)
    etas, kappas = (g.reshape(-1) for g in jnp.meshgrid(values, values, indexing="ij"))
    keys = jax.random.split(jax.random.PRNGKey(7), seeds)

    def cell(state, key, eta, kappa):
        game = dataclasses.replace(trainer.game, eta=eta, kappa=kappa)
        return evaluation.episode_returns(game, state.protagonist, state.adversary, key, episodes)

    over_seeds = jax.vmap(cell, in_axes=(0, 0, None, None))
    grid = jax.jit(jax.vmap(over_seeds, in_axes=(None, None, 0, 0)))
    with CompileMonitor() as mon:
        t0 = time.perf_counter()
        compiled = grid.lower(states, keys, etas, kappas).compile()
        t1 = time.perf_counter()
    out = np.asarray(_block(compiled(states, keys, etas, kappas)))
    t2 = time.perf_counter()
    _block(compiled(states, jax.random.split(jax.random.PRNGKey(8), seeds), etas, kappas))
    t3 = time.perf_counter()
    if out.shape != (grid_size**2, seeds, episodes) or not np.all(np.isfinite(out)):
        raise RuntimeError(f"grid returned shape {out.shape}, finite={np.all(np.isfinite(out))}")
    steps = grid_size**2 * seeds * episodes * trainer.env.episode_steps * cfg.action_repeat
    return {"env_steps_per_s": steps / (t3 - t2), "compile_s": t1 - t0,
            "first_call_s": t2 - t0, "measured_s": t3 - t2, "iterations": 1, "env_steps": steps,
            "peak_mem_mib": _peak_mib(), "program_mem_mib": _program_mib(compiled),
            "cache": mon.cache,
            "notes": (f"{grid_size}x{grid_size} budgets x {seeds} seeds x {episodes} episodes x "
                      f"{trainer.env.episode_steps} agent steps; wall incl. compile {t2 - t0:.1f}s, "
                      f"excl. compile {t3 - t2:.1f}s")}


def probe_compile(task: str, method: str, scale: str, seeds: int, cache_dir: str | None,
                  overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Build one `iterate` program from nothing (the body of the `probe` subprocess)."""
    t_start = time.perf_counter()
    if cache_dir:
        enable_compilation_cache(cache_dir)
    from asabench.trainer import make_train, seed_keys

    cfg = bench_config(task, method, scale, overrides)
    _set_precision(cfg)
    trainer = make_train(cfg)
    state = _block(trainer.init_seeds(seed_keys(range(seeds))))
    t_ready = time.perf_counter()
    with CompileMonitor() as mon:
        t0 = time.perf_counter()
        state, _ = _block(trainer.iterate(state, trainer.phase(0)))
        t1 = time.perf_counter()
    state, _ = _block(trainer.iterate(state, trainer.phase(1)))
    t2 = time.perf_counter()
    return {"compile_s": (t1 - t0) - (t2 - t1), "first_call_s": t1 - t0, "xla_compile_s": mon.backend_s,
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


# -- the harness ---------------------------------------------------------------------------------

def _set_precision(cfg) -> None:
    import jax

    jax.config.update("jax_default_matmul_precision", cfg.matmul_precision)


def _versions() -> dict[str, str]:
    import importlib.metadata as md
    import platform

    out = {"python": platform.python_version()}
    for name in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "playground", "brax", "flax", "optax", "asabench"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = "-"
    return out


def _git_commit() -> str:
    # An explicit ASABENCH_COMMIT wins: a copied working tree can carry a stale .git (the GPU
    # machine's copy reported the previous session's HEAD).
    if os.environ.get("ASABENCH_COMMIT"):
        return os.environ["ASABENCH_COMMIT"] + " (ASABENCH_COMMIT)"
    root = Path(__file__).resolve().parents[1]
    try:
        r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True,
                           text=True, timeout=10)
        if r.returncode == 0 and r.stdout.strip():
            commit = r.stdout.strip()
            d = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "asabench"],
                               cwd=root, capture_output=True, text=True, timeout=10)
            return commit + ("+dirty" if d.returncode == 0 and d.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        pass
    f = root / "wheelhouse" / "COMMIT"
    if f.is_file():
        return f.read_text().strip() + " (wheelhouse/COMMIT)"
    return "unknown"


def _device() -> tuple[str, str]:
    import jax

    d = jax.devices()[0]
    kind = str(getattr(d, "device_kind", d.platform))
    return kind, f"{len(jax.devices())} x {kind} ({d.platform})"


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.]+", "-", text).strip("-") or "device"


def _fmt(v: Any, col: str) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ""
    if isinstance(v, float):
        if col == "env_steps_per_s":
            return f"{v:,.0f}"
        if col.startswith("vs_"):
            return f"{v:.2f}x"
        if col.endswith("_mib"):
            return f"{v:,.0f}"
        return f"{v:.2f}" if abs(v) < 100 else f"{v:.0f}"
    return str(v).replace("|", "/").replace("\n", " ")


TABLE_COLUMNS = ["task", "row", "seeds", "env_steps_per_s", "compile_s", "first_call_s", "cache",
                 "vs_brax", "vs_ppo", "vs_floor", "vs_1seed", "peak_mem_mib", "program_mem_mib",
                 "notes", "error"]


def markdown_table(df, columns: Sequence[str] = TABLE_COLUMNS) -> str:
    cols = [c for c in columns if c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for _, r in df.iterrows():
        lines.append("| " + " | ".join(_fmt(r[c], c) for c in cols) + " |")
    return "\n".join(lines)


TARGETS = (
    ("ppo >= 1.0x brax", "vs_brax", lambda r: r["part"] == "ours" and r["method"] == "ppo" and r["seeds"] == 1, 1.0),
    ("asa >= 0.8x our ppo", "vs_ppo", lambda r: r["part"] == "ours" and r["method"] == "asa" and r["seeds"] == 1, 0.8),
    ("training >= 0.6x floor", "vs_floor", lambda r: r["part"] == "ours" and r["seeds"] == 1, 0.6),
    ("5 seeds >= 1.5x 1 seed", "vs_1seed", lambda r: r["part"] == "seeds" and r["seeds"] == 5, 1.5),
)


def _targets_md(df) -> str:
    out = []
    for name, col, pick, thr in TARGETS:
        for _, r in df.iterrows():
            v = r.get(col)
            if pick(r) and isinstance(v, float) and not math.isnan(v):
                out.append(f"- {r['task']} {r['row']}: {name}: {v:.2f}x -> {'met' if v >= thr else 'NOT met'}")
    for _, r in df.iterrows():
        v = r.get("compile_s")
        if r["part"] in ("ours", "seeds", "eval") and isinstance(v, float) and not math.isnan(v):
            out.append(f"- {r['task']} {r['row']}: compile <= 60 s: {v:.1f} s ({r.get('cache') or '?'})"
                       f" -> {'met' if v <= 60 else 'NOT met'}")
        w = r.get("first_call_s")
        if r["part"] == "eval" and isinstance(w, float) and not math.isnan(w):
            out.append(f"- {r['task']} eval grid <= 60 s (incl. compile): {w:.1f} s -> {'met' if w <= 60 else 'NOT met'}")
    return "\n".join(out) if out else "- (nothing measured yet)"


def _add_ratios(df) -> None:
    """Fill vs_brax, vs_ppo, vs_floor and vs_1seed from the rows of the same task."""
    for col in ("vs_brax", "vs_ppo", "vs_floor", "vs_1seed"):
        df[col] = np.nan
    sps = df["env_steps_per_s"].astype(float)
    for task in df["task"].unique():
        t = df["task"] == task

        def one(mask):
            v = sps[t & mask].dropna()
            return float(v.iloc[0]) if len(v) else float("nan")

        floor = one(df["part"] == "floor")
        brax = one(df["part"] == "brax")
        ours1 = (df["part"].isin(["ours", "seeds"])) & (df["seeds"] == 1)
        ppo = one(ours1 & (df["method"] == "ppo"))
        for i in df.index[t]:
            part, method, k, v = df.at[i, "part"], df.at[i, "method"], df.at[i, "seeds"], sps[i]
            if part in ("ours", "seeds", "brax") and not math.isnan(v):
                df.at[i, "vs_floor"] = v / floor
            if part == "ours" and method == "ppo":
                df.at[i, "vs_brax"] = v / brax
            if part == "ours" and method != "ppo":
                df.at[i, "vs_ppo"] = v / ppo
            if part == "seeds":
                df.at[i, "vs_1seed"] = v / one(ours1 & (df["method"] == method))
            if part == "cache":
                cold = df[t & (df["part"] == "ours") & (df["method"] == method) & (df["seeds"] == 1)]["compile_s"]
                if len(cold) and not math.isnan(float(cold.iloc[0])) and df.at[i, "compile_s"] > 0:
                    base = str(df.at[i, "notes"]).split("; in-process compile")[0]  # merge recomputes it
                    df.at[i, "notes"] = (f"{base}; in-process compile {float(cold.iloc[0]):.1f}s "
                                         f"-> saves {float(cold.iloc[0]) - df.at[i, 'compile_s']:.1f}s")


def _write(df, header: str, md_path: Path, csv_path: Path) -> None:
    md_path.parent.mkdir(parents=True, exist_ok=True)
    body = (header + "\n## Results\n\n" + markdown_table(df) + "\n\n## Targets\n\n" + _targets_md(df) + "\n")
    tmp = md_path.with_suffix(".md.tmp")
    tmp.write_text(body)
    tmp.replace(md_path)
    df.to_csv(csv_path, index=False)


def run_bench(tasks: Sequence[str], methods: Sequence[str], scale: str, out_dir: Path,
              seeds_list: Sequence[int] = (1, 2, 5), include_brax: bool = True, include_eval: bool = True,
              log: Callable[[str], None] = print, *, parts: Iterable[str] | None = None,
              seeds_methods: Sequence[str] = ("asa",), cache_dir: str | Path | None = DEFAULT_CACHE_DIR,
              cache_method: str | None = None, grid_size: int = 5, grid_episodes: int = 20,
              grid_seeds: int = 5, overrides: dict[str, Any] | None = None, tag: str = "",
              deadline_s: float | None = None, command_line: str | None = None,
              effort: dict[str, Any] | None = None, order: str = "priority"):
    """Measure every (task, row) and write `out_dir/<date>-<card>[-tag].md` and `.csv`. -> DataFrame.

    tasks: Playground task names (e.g. PendulumSwingup, CheetahRun, FingerSpin).
    methods: methods of the `ours` rows (ppo, nr, atla, nhybrid, asa; na also works). ppo is the
        denominator of every vs_ppo ratio, so keep it in.
    scale: 'paper' (num_envs 2048, batch 1024, unroll 25, 32 minibatches, 4 epochs; the task's own
        defaults win, so PendulumSwingup keeps its 8 epochs and action_repeat 4) or 'cpu' (tiny).
    out_dir: where the Markdown and CSV files go (created).
    seeds_list: K values of the `seeds` rows (K seeds vmapped in one program).
    include_brax / include_eval: shortcuts that drop the `brax` / `eval` rows.
    log: called with one progress line (timestamped) per event.
    parts: subset of floor, brax, ours, seeds, eval, cache (None: all of them).
    seeds_methods: methods measured with each K of seeds_list.
    cache_dir: JAX persistent compilation cache directory, used for this run only (JAX's previous
        settings come back afterwards). None: keep JAX's current settings; the `cache` row then uses
        the directory already configured, or fails if there is none.
    cache_method: method of the `cache` row (default: asa if measured, else the first method).
    grid_size / grid_episodes / grid_seeds: the evaluation grid (grid_size^2 budget cells in
        0.05..0.25, episodes per cell and seed, seeds).
    overrides: TrainConfig keys applied on top of the scale (e.g. {"impl": "warp"}).
    tag: appended to the file names (use it when one results day is split over several runs).
    deadline_s: wall-clock budget; rows that would start after it are recorded as skipped.
    command_line: recorded in the header (default: sys.argv).
    effort: overrides of EFFORT[scale] (min_iters, min_seconds, max_iters, brax_epochs, ...).
    order: 'priority' (default: every task's floor, ours ppo, brax, ours asa rows first, then the
        seeds, eval, other-method and cache rows) or 'task' (one task after another).
    """
    t_start = time.monotonic()
    wanted = list(ALL_PARTS if parts is None else parts)
    bad = [p for p in wanted if p not in ALL_PARTS]
    if bad:
        raise ValueError(f"unknown parts {bad}; valid: {', '.join(ALL_PARTS)}")
    if not include_brax and "brax" in wanted:
        wanted.remove("brax")
    if not include_eval and "eval" in wanted:
        wanted.remove("eval")
    if scale not in SCALES:
        raise ValueError(f"unknown scale '{scale}'; valid: {', '.join(SCALES)}")
    if order not in ("priority", "task"):
        raise ValueError(f"unknown order '{order}'; valid: priority, task")
    eff = dict(EFFORT[scale], **(effort or {}))
    seeds_list = [int(k) for k in seeds_list]
    methods = list(methods)
    with compilation_cache(cache_dir) as cache_path:
        return _run_bench(tasks, methods, scale, Path(out_dir), seeds_list, wanted, log, seeds_methods,
                          cache_path, cache_method, grid_size, grid_episodes, grid_seeds, overrides, tag,
                          deadline_s, command_line, eff, t_start, order)


def _run_bench(tasks, methods, scale, out_dir, seeds_list, wanted, log, seeds_methods, cache_path,
               cache_method, grid_size, grid_episodes, grid_seeds, overrides, tag, deadline_s,
               command_line, eff, t_start, order):
    import jax
    import pandas as pd

    if cache_method is None:
        cache_method = "asa" if "asa" in methods else (methods[0] if methods else "ppo")

    def say(msg: str) -> None:
        log(f"[{_now()} +{time.monotonic() - t_start:6.1f}s] {msg}")

    card, device_desc = _device()
    versions = _versions()
    stamp = _dt.date.today().isoformat()
    name = f"{stamp}-{_slug(card)}" + (f"-{_slug(tag)}" if tag else "")
    out_dir = Path(out_dir)
    md_path, csv_path = out_dir / f"{name}.md", out_dir / f"{name}.csv"
    cmd = command_line or " ".join(shlex.quote(a) for a in sys.argv)

    cfg_lines = []
    for task in tasks:
        try:
            c = bench_config(task, "ppo", scale, overrides)
            cfg_lines.append(
                f"- {task}: num_envs {c.num_envs}, batch_size {c.batch_size}, unroll_length {c.unroll_length}, "
                f"num_minibatches {c.num_minibatches}, num_updates_per_batch {c.num_updates_per_batch}, "
                f"action_repeat {c.action_repeat}, episode_length {c.episode_length}, "
                f"env steps/iteration {c.env_steps_per_iteration:,}, impl {c.impl}, "
                f"matmul_precision {c.matmul_precision}, config hash (ppo) {c.hash()}")
        except Exception as e:  # noqa: BLE001
            cfg_lines.append(f"- {task}: config error: {e}")
    env_flags = {k: os.environ[k] for k in ("XLA_PYTHON_CLIENT_PREALLOCATE", "XLA_PYTHON_CLIENT_MEM_FRACTION",
                                            "XLA_PYTHON_CLIENT_ALLOCATOR", "XLA_FLAGS") if k in os.environ}
    header = "\n".join([
        f"# asabench speed benchmark: {card}, {stamp}",
        "",
        f"- device: {device_desc}",
        "- versions: " + ", ".join(f"{k} {v}" for k, v in versions.items()),
        f"- commit: {_git_commit()}",
        f"- command: `{cmd}`",
        f"- scale: {scale}; methods: {', '.join(methods)} (eta=kappa={BUDGET} where the method perturbs); "
        f"parts: {', '.join(wanted)}; seeds_list: {seeds_list} for {', '.join(seeds_methods)}",
        f"- eval grid: {grid_size}x{grid_size} budgets in 0.05..0.25, {grid_seeds} seeds, {grid_episodes} episodes",
        f"- persistent compilation cache: {cache_path or 'off'}; env: {env_flags or 'no XLA_* variables'}",
        f"- effort: {eff}",
        "- peak_mem_mib: the allocator's peak bytes in use in this process so far (monotone over the run); "
        "program_mem_mib: XLA's estimate for that one program (arguments + outputs + temporaries - donated).",
        "",
        "## Config",
        "",
        *cfg_lines,
        "",
    ])

    rows: list[dict[str, Any]] = []

    part_rank = {p: i for i, p in enumerate(("floor", "brax", "ours", "seeds", "eval", "cache"))}
    method_rank = {m: i for i, m in enumerate(["ppo"] + [m for m in methods if m != "ppo"])}

    def snapshot():
        df = pd.DataFrame(rows, columns=COLUMNS) if rows else pd.DataFrame(columns=COLUMNS)
        if len(df):
            _add_ratios(df)
            key = [(list(tasks).index(r.task) if r.task in tasks else 99, part_rank.get(r.part, 99),
                    method_rank.get(r.method, 99), r.seeds) for r in df.itertuples()]
            df = df.iloc[sorted(range(len(df)), key=key.__getitem__)].reset_index(drop=True)
        return df

    def record(task, row, part, method, seeds, num_envs, fn):
        base = {c: np.nan for c in COLUMNS}
        base.update(task=task, row=row, part=part, method=method, seeds=seeds, num_envs=num_envs,
                    cache="", notes="", error="")
        if deadline_s is not None and time.monotonic() - t_start > deadline_s:
            base["error"] = f"skipped: past the {deadline_s:.0f}s time budget"
            say(f"{task} {row}: skipped (time budget)")
        else:
            say(f"{task} {row}: start")
            try:
                base.update(fn())
                say(f"{task} {row}: {base['env_steps_per_s']:,.0f} env steps/s, compile {base['compile_s']:.1f}s"
                    + (f" ({base['cache']})" if base.get("cache") else ""))
            except Exception as e:  # noqa: BLE001 - one failing row must not end the run
                msg = f"{type(e).__name__}: {e}".strip()
                base["error"] = " ".join(msg.split())[:500]
                say(f"{task} {row}: FAILED {base['error']}")
                log(traceback.format_exc())
        rows.append(base)
        _write(snapshot(), header, md_path, csv_path)

    # Jobs in priority order: with order='priority' every task's floor, ppo, brax and asa rows
    # come before any task's remaining rows, so a run cut short by its deadline still has the
    # rows the targets need for every task; order='task' finishes one task before the next.
    programs: dict[str, _Programs] = {task: _Programs() for task in tasks}
    cfgs: dict[tuple[str, str], Any] = {}

    def cfg_of(task, m):
        if (task, m) not in cfgs:
            cfgs[task, m] = bench_config(task, m, scale, overrides)
        return cfgs[task, m]

    def n_envs(task):
        try:
            return cfg_of(task, "ppo").num_envs
        except Exception:  # noqa: BLE001
            return np.nan

    others = [m for m in methods if m not in ("ppo", "asa")]
    em = "asa" if "asa" in methods or not methods else methods[0]
    jobs: list[tuple[int, int, tuple]] = []
    for ti, task in enumerate(tasks):
        n = n_envs(task)

        def add(stage, *spec):
            jobs.append((stage, ti, spec))

        if "floor" in wanted:
            add(0, task, "floor (random actions)", "floor", "", 1, n,
                lambda task=task: measure_floor(task, cfg_of(task, "ppo"), eff))
        for stage, m in ((1, "ppo"), (3, "asa")):
            if "ours" in wanted and m in methods:
                add(stage, task, f"ours {m}", "ours", m, 1, n,
                    lambda task=task, m=m: measure_ours(programs[task], cfg_of(task, m), 1, eff))
        if "brax" in wanted:
            add(2, task, "brax ppo", "brax", "ppo", 1, n,
                lambda task=task: measure_brax(task, cfg_of(task, "ppo"), eff))
        if "seeds" in wanted:
            for m in seeds_methods:
                for k in seeds_list:
                    if k == 1 and "ours" in wanted and m in methods:
                        continue  # the `ours` row is the same program
                    add(4, task, f"{m} x{k} seeds", "seeds", m, k, n,
                        lambda task=task, m=m, k=k: measure_ours(programs[task], cfg_of(task, m), k, eff))
        if "eval" in wanted:
            add(5, task, f"eval grid {grid_size}x{grid_size} ({em})", "eval", em, grid_seeds,
                grid_size**2 * grid_seeds * grid_episodes,
                lambda task=task: measure_eval_grid(programs[task], cfg_of(task, em), grid_size,
                                                    grid_episodes, grid_seeds))
        if "ours" in wanted:
            for m in others:
                add(6, task, f"ours {m}", "ours", m, 1, n,
                    lambda task=task, m=m: measure_ours(programs[task], cfg_of(task, m), 1, eff))
        if "cache" in wanted:
            add(7, task, f"cache hit: {cache_method} iterate", "cache", cache_method, 1, n,
                lambda task=task: measure_cache_probe(task, cache_method, scale, cache_path, overrides))
    jobs.sort(key=(lambda j: (j[0], j[1])) if order == "priority" else (lambda j: (j[1], j[0])))

    old_precision = jax.config.jax_default_matmul_precision
    try:
        for i, (_, _, (task, row, part, method, k, n, fn)) in enumerate(jobs):
            try:
                _set_precision(cfg_of(task, "ppo"))
            except Exception:  # noqa: BLE001 - the row itself reports the config error
                pass
            record(task, row, part, method, k, n, fn)
            if order == "task" and (i + 1 == len(jobs) or jobs[i + 1][2][0] != task):
                # A task's programs are done with: free them. On the CPU, some 30 programs in one
                # process exhausted XLA's JIT code memory ("LLVM ERROR: Unable to allocate section memory").
                programs[task].trainers.clear()
                jax.clear_caches()
    finally:
        jax.config.update("jax_default_matmul_precision", old_precision)
        programs.clear()

    df = snapshot()
    _write(df, header, md_path, csv_path)
    df.attrs["md_path"], df.attrs["csv_path"] = str(md_path), str(csv_path)
    log(markdown_table(df))
    log(f"wrote {md_path} and {csv_path}")
    return df


def _raise(e: BaseException):
    raise e


def merge_results(csv_paths: Sequence[str | Path], out_md: str | Path):
    """Combine the CSVs of several runs (e.g. one per task or per method subset) into one table.

    Rows are keyed by (task, row); a later file wins, and a row without an error wins over one
    with. The ratios are recomputed across the merged rows, so a run holding only nr/atla rows
    gets its vs_ppo from another run's ppo row (compare only rows measured on the same card).
    Writes `out_md` and the CSV beside it. -> DataFrame.
    """
    import pandas as pd

    frames = []
    for i, path in enumerate(csv_paths):
        f = pd.read_csv(path)
        f["_file"], f["_i"] = i, range(len(f))
        frames.append(f)
    df = pd.concat(frames, ignore_index=True)
    for col in ("notes", "error", "cache", "method"):
        df[col] = df[col].fillna("").astype(str)
    df["_ok"] = df["error"] == ""
    df = df.sort_values(["_ok", "_file", "_i"]).drop_duplicates(["task", "row"], keep="last")
    task_order = list(dict.fromkeys(df.sort_values(["_file", "_i"])["task"]))
    part_rank = {p: i for i, p in enumerate(("floor", "brax", "ours", "seeds", "eval", "cache"))}
    method_rank = {m: i for i, m in enumerate(("ppo",) + tuple(m for m in ALL_METHODS if m != "ppo"))}
    df["_k"] = [(task_order.index(r.task), part_rank.get(r.part, 99), method_rank.get(r.method, 99), r.seeds)
                for r in df.itertuples()]
    df = df.sort_values("_k").drop(columns=["_file", "_i", "_ok", "_k"]).reset_index(drop=True)
    _add_ratios(df)
    lines = ["# asabench speed benchmark: merged results", "", "Sources:", ""]
    for path in csv_paths:
        lines.append(f"- `{path}`")
        md = Path(path).with_suffix(".md")
        if md.is_file():
            for ln in md.read_text().splitlines():
                if ln.startswith(("- device:", "- versions:", "- commit:", "- command:", "- scale:")):
                    lines.append("  " + ln)
    lines.append("")
    out_md = Path(out_md)
    _write(df, "\n".join(lines), out_md, out_md.with_suffix(".csv"))
    return df


def _split(text: str | Sequence[str] | None) -> list[str]:
    if text is None:
        return []
    if isinstance(text, str):
        return [t.strip() for t in text.split(",") if t.strip()]
    return [str(t) for t in text]


def bench_command(tasks: str | Sequence[str] = ",".join(PAPER_TASKS),
                  methods: str | Sequence[str] = ",".join(ALL_METHODS),
                  scale: str = "paper", out_dir: str | Path = "benchmarks/results",
                  seeds: str | Sequence[int] = "1,2,5", parts: str | Sequence[str] = ",".join(ALL_PARTS),
                  seeds_methods: str | Sequence[str] = "asa", cache_dir: str | None = DEFAULT_CACHE_DIR,
                  grid_size: int = 5, grid_episodes: int = 20, grid_seeds: int = 5,
                  overrides: Sequence[str] | None = None, tag: str = "", deadline_s: float | None = None,
                  command_line: str | None = None, order: str = "priority",
                  log: Callable[[str], None] = print) -> Path:
    """CLI entry: parse comma-separated strings, run `run_bench`, return the Markdown file's path.

    tasks: comma-separated task names.  methods: comma-separated methods of the `ours` rows.
    scale: 'paper' or 'cpu'.  out_dir: results directory.  seeds: K values for the `seeds` rows,
    e.g. "1,2,5".  parts: comma-separated subset of floor,brax,ours,seeds,eval,cache.
    seeds_methods: methods measured with each K.  cache_dir: persistent compilation cache ('' or
    'none': off).  grid_size/grid_episodes/grid_seeds: the evaluation grid.  overrides: TrainConfig
    `key=value` items applied on top of the scale.  tag: file-name suffix.  deadline_s: wall-clock
    budget after which remaining rows are recorded as skipped.  command_line: for the header.
    order: 'priority' or 'task' (see `run_bench`).  log: where progress lines go.
    """
    from asabench.config import parse_overrides

    if cache_dir is not None and str(cache_dir).strip().lower() in ("", "none", "off"):
        cache_dir = None
    df = run_bench(_split(tasks), _split(methods), scale, Path(out_dir),
              seeds_list=[int(s) for s in _split(seeds if isinstance(seeds, str) else [str(s) for s in seeds])],
              log=log, parts=_split(parts), seeds_methods=_split(seeds_methods), cache_dir=cache_dir,
              grid_size=grid_size, grid_episodes=grid_episodes, grid_seeds=grid_seeds,
              overrides=parse_overrides(list(overrides or [])), tag=tag, deadline_s=deadline_s,
              command_line=command_line, order=order)
    return Path(df.attrs["md_path"])


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m asabench.bench", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run the benchmark")
    r.add_argument("--tasks", default=",".join(PAPER_TASKS))
    r.add_argument("--methods", default=",".join(ALL_METHODS))
    r.add_argument("--scale", default="paper", choices=sorted(SCALES))
    r.add_argument("--out-dir", default="benchmarks/results")
    r.add_argument("--seeds", default="1,2,5")
    r.add_argument("--parts", default=",".join(ALL_PARTS))
    r.add_argument("--seeds-methods", default="asa")
    r.add_argument("--cache-dir", default=DEFAULT_CACHE_DIR)
    r.add_argument("--grid-size", type=int, default=5)
    r.add_argument("--grid-episodes", type=int, default=20)
    r.add_argument("--grid-seeds", type=int, default=5)
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    r.add_argument("--tag", default="")
    r.add_argument("--deadline-s", type=float, default=None)
    r.add_argument("--order", default="priority", choices=["priority", "task"])
    mg = sub.add_parser("merge", help="combine the CSVs of several runs into one table")
    mg.add_argument("csv", nargs="+")
    mg.add_argument("--out", required=True, help="the merged Markdown file (the CSV goes beside it)")
    q = sub.add_parser("probe", help="(internal) compile one iterate program and print PROBE {json}")
    q.add_argument("--task", required=True)
    q.add_argument("--method", required=True)
    q.add_argument("--scale", required=True)
    q.add_argument("--seeds", type=int, default=1)
    q.add_argument("--cache-dir", default=None)
    q.add_argument("--overrides", default="{}")
    a = p.parse_args(argv)
    if a.cmd == "merge":
        df = merge_results(a.csv, a.out)
        print(markdown_table(df))
        print(f"wrote {a.out}")
        return 0
    if a.cmd == "probe":
        res = probe_compile(a.task, a.method, a.scale, a.seeds, a.cache_dir, json.loads(a.overrides))
        print("PROBE " + json.dumps(res), flush=True)
        return 0
    bench_command(tasks=a.tasks, methods=a.methods, scale=a.scale, out_dir=a.out_dir, seeds=a.seeds,
                  parts=a.parts, seeds_methods=a.seeds_methods, cache_dir=a.cache_dir, grid_size=a.grid_size,
                  grid_episodes=a.grid_episodes, grid_seeds=a.grid_seeds, overrides=a.overrides, tag=a.tag,
                  deadline_s=a.deadline_s, order=a.order,
                  command_line="python -m asabench.bench " + shlex.join(list(argv if argv is not None else sys.argv[1:])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
