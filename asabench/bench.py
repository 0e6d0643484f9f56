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
- ``interleaved``: every method's one-seed ``iterate`` again, timed round-robin (a few seconds
  each per round, odd rounds reversed), so that a machine's drift over minutes hits all methods
  alike; vs_ppo is the median of per-round ratios. On a shared CPU only these ratios hold up.

Every row is measured inside its own ``try``: a failure records its error text in the row and the
run goes on. The Markdown table and a CSV are rewritten after every row, so a run cut short still
leaves its results.

Command line (what tools/gpu_bench.sh calls; the project CLI calls `bench_command`):

    python -m asabench.bench run --tasks CheetahRun --scale paper --out-dir benchmarks/results
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import platform
import re
import shlex
import subprocess
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

# The measurements live in bench_measure; their names stay importable from here.
from asabench.bench_measure import (  # noqa: F401
    PAPER_TASKS,
    ALL_METHODS,
    ALL_PARTS,
    DEFAULT_CACHE_DIR,
    BUDGET,
    SCALES,
    EFFORT,
    CompileMonitor,
    _Programs,
    _block,
    _now,
    _set_precision,
    bench_config,
    brax_jax_shim,
    compilation_cache,
    current_cache_dir,
    enable_compilation_cache,
    measure_brax,
    measure_cache_probe,
    measure_eval_grid,
    measure_floor,
    measure_interleaved,
    measure_ours,
    method_budgets,
    probe_compile,
)

COLUMNS = ["task", "row", "part", "method", "seeds", "num_envs", "env_steps_per_s", "compile_s",
           "first_call_s", "measured_s", "iterations", "env_steps", "peak_mem_mib",
           "program_mem_mib", "cache", "vs_brax", "vs_ppo", "vs_floor", "vs_1seed", "round_sps", "notes", "error"]
# Rows sort by part in this order (then method, ppo first, then seeds).
PART_RANK = {p: i for i, p in enumerate(ALL_PARTS)}


# -- the harness ---------------------------------------------------------------------------------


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
    where = f"{d.platform}; {_cpu_model()}, {os.cpu_count()} cores" if d.platform == "cpu" else d.platform
    return kind, f"{len(jax.devices())} x {kind} ({where})"


def _cpu_model() -> str:
    """The host CPU's name, which a CPU timing is only comparable within."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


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
    ("asa >= 0.8x our ppo, interleaved", "vs_ppo", lambda r: r["part"] == "interleaved" and r["method"] == "asa", 0.8),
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
            # an empty cache column: the persistent cache was off or never consulted
            out.append(f"- {r['task']} {r['row']}: compile <= 60 s: {v:.1f} s ({r.get('cache') or 'no persistent cache'})"
                       f" -> {'met' if v <= 60 else 'NOT met'}")
        w = r.get("first_call_s")
        if r["part"] == "eval" and isinstance(w, float) and not math.isnan(w):
            out.append(f"- {r['task']} eval grid <= 60 s (incl. compile): {w:.1f} s -> {'met' if w <= 60 else 'NOT met'}")
    return "\n".join(out) if out else "- (nothing measured yet)"


def _rounds(v) -> list[float]:
    return [float(x) for x in str(v).split(";")] if isinstance(v, str) and v else []


def _add_ratios(df) -> None:
    """Fill vs_brax, vs_ppo, vs_floor and vs_1seed from the rows of the same task.

    An `interleaved` row's vs_ppo is the median over rounds of its rate over the interleaved ppo
    row's rate in the same round (both timed seconds apart), not a ratio of the two medians."""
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
        ppo_rounds = _rounds(next(iter(df.loc[t & (df["part"] == "interleaved") & (df["method"] == "ppo"),
                                              "round_sps"]), ""))
        for i in df.index[t]:
            part, method, k, v = df.at[i, "part"], df.at[i, "method"], df.at[i, "seeds"], sps[i]
            if part in ("ours", "seeds", "brax", "interleaved") and not math.isnan(v):
                df.at[i, "vs_floor"] = v / floor
            if part == "ours" and method == "ppo":
                df.at[i, "vs_brax"] = v / brax
            if part == "ours" and method != "ppo":
                df.at[i, "vs_ppo"] = v / ppo
            if part == "interleaved" and method != "ppo":
                mine = _rounds(df.at[i, "round_sps"])
                if mine and len(mine) == len(ppo_rounds):
                    df.at[i, "vs_ppo"] = float(np.median([a / b for a, b in zip(mine, ppo_rounds)]))
            if part == "seeds":
                df.at[i, "vs_1seed"] = v / one(ours1 & (df["method"] == method))
            if part == "cache":
                cold = df[t & (df["part"] == "ours") & (df["method"] == method) & (df["seeds"] == 1)]["compile_s"]
                if len(cold) and not math.isnan(float(cold.iloc[0])) and df.at[i, "compile_s"] > 0:
                    base = str(df.at[i, "notes"]).split("; in-process compile")[0]  # merge recomputes it
                    df.at[i, "notes"] = (f"{base}; in-process compile {float(cold.iloc[0]):.1f}s "
                                         f"-> saves {float(cold.iloc[0]) - df.at[i, 'compile_s']:.1f}s")


# Columns that only the CSV carries: each row names the device and code that measured it, so a
# CSV read without its .md (or merged from several runs) still says where its numbers came from.
SOURCE_COLUMNS = ["device", "commit"]


def _write(df, header: str, md_path: Path, csv_path: Path, source: dict[str, str] | None = None) -> None:
    """source: {'device': ..., 'commit': ...} stamped on every row of the CSV (None: the rows carry their own)."""
    md_path.parent.mkdir(parents=True, exist_ok=True)
    body = (header + "\n## Results\n\n" + markdown_table(df) + "\n\n## Targets\n\n" + _targets_md(df) + "\n")
    tmp = md_path.with_suffix(".md.tmp")
    tmp.write_text(body)
    tmp.replace(md_path)
    (df.assign(**source) if source else df).to_csv(csv_path, index=False)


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
    parts: subset of floor, brax, ours, seeds, eval, cache, interleaved (None: all of them).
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
        first K of seeds_list above one, the eval grid, the other K, the other methods and the
        cache rows, then the interleaved rows) or 'task' (one task after another, in that order).
    """
    t_start = time.monotonic()
    from asabench.config import ConfigError
    from asabench.methods import get_method
    from asabench.tasks import check_task

    # Everything is checked before the first row: a typo must not cost a compile, nor write a
    # results file of error rows.
    for task in tasks:
        check_task(task)
    for m in list(methods) + list(seeds_methods):
        get_method(m)
    wanted = list(ALL_PARTS if parts is None else parts)
    bad = [p for p in wanted if p not in ALL_PARTS]
    if bad or not wanted:
        raise ConfigError(f"unknown parts {bad}; valid: {', '.join(ALL_PARTS)}" if bad
                          else f"no parts to measure; valid: {', '.join(ALL_PARTS)}")
    seeds_list = [int(k) for k in seeds_list]
    if not tasks or any(k <= 0 for k in seeds_list):
        raise ConfigError(f"bench needs at least one task and positive seed counts (got tasks {list(tasks)}, "
                          f"seeds {list(seeds_list)})")
    if not include_brax and "brax" in wanted:
        wanted.remove("brax")
    if not include_eval and "eval" in wanted:
        wanted.remove("eval")
    if scale not in SCALES:
        raise ConfigError(f"unknown scale '{scale}'; valid: {', '.join(SCALES)}")
    if order not in ("priority", "task"):
        raise ConfigError(f"unknown order '{order}'; valid: priority, task")
    for name, value in (("grid-size", grid_size), ("grid-episodes", grid_episodes), ("grid-seeds", grid_seeds)):
        if int(value) != value or value <= 0:
            raise ConfigError(f"--{name} must be a positive integer (got {value})")
    if deadline_s is not None and not (math.isfinite(deadline_s) and deadline_s > 0):
        raise ConfigError(f"the time budget must be a positive number of seconds (got {deadline_s})")
    # Every row's config, so that a bad --set fails here and not as a row of errors.
    for task in tasks:
        for m in dict.fromkeys(["ppo", *methods, *seeds_methods]):
            bench_config(task, m, scale, overrides)
    out_dir = Path(out_dir)
    try:  # made now: a path that cannot hold the results must not cost the rows' measurements
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"--out {out_dir} cannot hold the results files ({e.strerror}); name a directory") from None
    eff = dict(EFFORT[scale], **(effort or {}))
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
    source = {"device": device_desc, "commit": _git_commit()}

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
        f"- commit: {source['commit']}",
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

    method_rank = {m: i for i, m in enumerate(["ppo"] + [m for m in methods if m != "ppo"])}

    def snapshot():
        df = pd.DataFrame(rows, columns=COLUMNS) if rows else pd.DataFrame(columns=COLUMNS)
        if len(df):
            _add_ratios(df)
            key = [(list(tasks).index(r.task) if r.task in tasks else 99, PART_RANK.get(r.part, 99),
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
                compiled = (f", compile {base['compile_s']:.1f}s" if math.isfinite(base["compile_s"]) else "")
                say(f"{task} {row}: {base['env_steps_per_s']:,.0f} env steps/s{compiled}"
                    + (f" ({base['cache']})" if base.get("cache") else ""))
            except Exception as e:  # noqa: BLE001 - one failing row must not end the run
                msg = f"{type(e).__name__}: {e}".strip()
                base["error"] = " ".join(msg.split())[:500]
                say(f"{task} {row}: FAILED {base['error']}")
                log(traceback.format_exc())
        rows.append(base)
        _write(snapshot(), header, md_path, csv_path, source)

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
            # The first K above one is the target's (5 by default), so it runs before the eval
            # grid; further K (2) come after it, where a deadline drops them first.
            target_k = next((k for k in seeds_list if k != 1), None)
            for m in seeds_methods:
                for k in seeds_list:
                    if k == 1 and "ours" in wanted and m in methods:
                        continue  # the `ours` row is the same program
                    add(4 if k in (1, target_k) else 6, task, f"{m} x{k} seeds", "seeds", m, k, n,
                        lambda task=task, m=m, k=k: measure_ours(programs[task], cfg_of(task, m), k, eff))
        if "eval" in wanted:
            add(5, task, f"eval grid {grid_size}x{grid_size} ({em})", "eval", em, grid_seeds,
                grid_size**2 * grid_seeds * grid_episodes,
                lambda task=task: measure_eval_grid(programs[task], cfg_of(task, em), grid_size,
                                                    grid_episodes, grid_seeds))
        if "ours" in wanted:
            for m in others:
                add(7, task, f"ours {m}", "ours", m, 1, n,
                    lambda task=task, m=m: measure_ours(programs[task], cfg_of(task, m), 1, eff))
        if "cache" in wanted:
            add(8, task, f"cache hit: {cache_method} iterate", "cache", cache_method, 1, n,
                lambda task=task: measure_cache_probe(task, cache_method, scale, cache_path, overrides))
        if "interleaved" in wanted:
            # One measurement makes every method's row: the first row to run it keeps the result
            # (or its error), and the other rows only read it. ppo is timed
            # even when --methods leaves it out: it is every interleaved ratio's anchor.
            both = ["ppo"] + [m for m in methods if m != "ppo"]
            memo: dict[str, Any] = {}

            def rounds_of(m, task=task, both=both, memo=memo):
                if not memo:
                    try:
                        memo["rows"] = measure_interleaved(programs[task], {x: cfg_of(task, x) for x in both}, eff)
                    except Exception as e:  # noqa: BLE001 - recorded in every row by record()
                        memo["error"] = e
                if "error" in memo:
                    raise memo["error"]
                return memo["rows"][m]

            for m in both:
                add(9, task, f"interleaved {m}", "interleaved", m, 1, n, lambda m=m, f=rounds_of: f(m))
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
    _write(df, header, md_path, csv_path, source)
    df.attrs["md_path"], df.attrs["csv_path"] = str(md_path), str(csv_path)
    log(markdown_table(df))
    log(f"wrote {md_path} and {csv_path}")
    return df


def _raise(e: BaseException):
    raise e


def _source_of(frame, md_lines: list[str], col: str) -> str:
    """What produced a results CSV's rows: its `col` column where that holds one value, else the
    `- col:` line of the .md beside it (files from before the CSV had the column); '' if neither."""
    values = set(frame[col].dropna().astype(str)) - {""} if col in frame.columns else set()
    if len(values) == 1:
        return values.pop()
    key = f"- {col}:"
    return next((ln[len(key):].strip() for ln in md_lines if ln.startswith(key)), "")


def merge_results(csv_paths: Sequence[str | Path], out_md: str | Path):
    """Combine the CSVs of several runs (e.g. one per task or per method subset) into one table.

    Rows are keyed by (task, row); a later file wins, and a row without an error wins over one
    with. The ratios are recomputed across the merged rows, so a run holding only nr/atla rows
    gets its vs_ppo from another run's ppo row (compare only rows measured on the same card).
    Writes `out_md` and the CSV beside it. -> DataFrame.
    """
    import pandas as pd

    devices, frames = {}, []
    for i, path in enumerate(csv_paths):
        f = pd.read_csv(path)
        md = Path(path).with_suffix(".md")
        lines = md.read_text().splitlines() if md.is_file() else []
        stamps = {col: _source_of(f, lines, col) for col in SOURCE_COLUMNS}
        for col, stamp in stamps.items():  # a merged file's rows keep their own; rows without one get the file's
            f[col] = f[col].fillna("").astype(str).replace("", stamp) if col in f.columns else stamp
        devices[str(path)] = stamps["device"]
        f["_file"], f["_i"] = i, range(len(f))
        frames.append(f)
    unknown = [Path(p).name for p, d in devices.items() if not d]
    if unknown and len(csv_paths) > 1:  # the merged ratios would rest on a device nobody recorded
        raise ValueError(f"cannot tell which device produced {', '.join(unknown)}: no device column in it and "
                         "no '- device:' line in the .md beside it; merge only results files the harness wrote")
    if len(set(devices.values())) > 1:  # a ratio across cards compares two machines, which the harness never does
        raise ValueError("cannot merge runs from different devices: "
                         + "; ".join(f"{Path(p).name}: {d}" for p, d in devices.items()))
    df = pd.concat(frames, ignore_index=True)
    for col in COLUMNS:  # files written before a column existed (round_sps came with `interleaved`)
        if col not in df.columns:
            df[col] = np.nan
    for col in ("notes", "error", "cache", "method", *SOURCE_COLUMNS):
        df[col] = df[col].fillna("").astype(str)
    df["_ok"] = df["error"] == ""
    df = df.sort_values(["_ok", "_file", "_i"]).drop_duplicates(["task", "row"], keep="last")
    task_order = list(dict.fromkeys(df.sort_values(["_file", "_i"])["task"]))
    method_rank = {m: i for i, m in enumerate(("ppo",) + tuple(m for m in ALL_METHODS if m != "ppo"))}
    df["_k"] = [(task_order.index(r.task), PART_RANK.get(r.part, 99), method_rank.get(r.method, 99), r.seeds)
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
    if len(csv_paths) > 1:
        lines += ["", "All sources ran on the same card. A ratio between rows of different sources "
                      "compares separate commands (separate processes, possibly minutes apart), not "
                      "rows of one run; the `Sources` above say which row came from which."]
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
    e.g. "1,2,5".  parts: comma-separated subset of
    floor,brax,ours,seeds,eval,cache,interleaved.
    seeds_methods: methods measured with each K.  cache_dir: persistent compilation cache ('' or
    'none': off).  grid_size/grid_episodes/grid_seeds: the evaluation grid.  overrides: TrainConfig
    `key=value` items applied on top of the scale.  tag: file-name suffix.  deadline_s: wall-clock
    budget after which remaining rows are recorded as skipped.  command_line: for the header.
    order: 'priority' or 'task' (see `run_bench`).  log: where progress lines go.
    """
    from asabench.config import ConfigError, parse_overrides

    if cache_dir is not None and str(cache_dir).strip().lower() in ("", "none", "off"):
        cache_dir = None
    try:
        seeds_list = [int(s) for s in _split(seeds if isinstance(seeds, str) else [str(s) for s in seeds])]
    except ValueError:
        raise ConfigError(f"--seeds takes comma-separated seed counts, e.g. 1,2,5 (got '{seeds}')") from None
    df = run_bench(_split(tasks), _split(methods), scale, Path(out_dir), seeds_list=seeds_list,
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
        try:
            df = merge_results(a.csv, a.out)
        except (ValueError, OSError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(markdown_table(df))
        print(f"wrote {a.out}")
        return 0
    if a.cmd == "probe":
        res = probe_compile(a.task, a.method, a.scale, a.seeds, a.cache_dir, json.loads(a.overrides))
        print("PROBE " + json.dumps(res), flush=True)
        return 0
    from asabench.config import ConfigError

    try:
        bench_command(tasks=a.tasks, methods=a.methods, scale=a.scale, out_dir=a.out_dir, seeds=a.seeds,
                      parts=a.parts, seeds_methods=a.seeds_methods, cache_dir=a.cache_dir, grid_size=a.grid_size,
                      grid_episodes=a.grid_episodes, grid_seeds=a.grid_seeds, overrides=a.overrides, tag=a.tag,
                      deadline_s=a.deadline_s, order=a.order,
                      command_line="python -m asabench.bench " + shlex.join(list(argv if argv is not None else sys.argv[1:])))
    except ConfigError as e:  # bad input, found before any row ran
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # gpu_bench.sh's hard limit sends SIGINT; the table is rewritten after every row
        print("stopped: interrupted mid-row; the results files hold every row finished before it", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
