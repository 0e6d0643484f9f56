"""Where one training iteration spends its time on the device: a jax.profiler trace, summarised.

    python -m asabench.profiling --task PendulumSwingup --method ppo --out prof/ [--cache-dir DIR]

Compiles `Trainer.iterate` at the benchmark's paper scale, runs it once untraced, then traces
`--iterations` more and writes the Perfetto trace under `--out`. The summary (also `summary.md`)
gives the wall time per iteration, the time the GPU streams were busy (union of kernel
intervals), and the kernels that took the most device time, grouped by name. A busy fraction far
below 1 means the iteration is bound by launch latency or host gaps, not by GPU work.
"""

from __future__ import annotations

import argparse
import sys
import gzip
import json
import re
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Sequence


def _device_pids(events: list[dict[str, Any]]) -> set:
    pids = set()
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "process_name":
            name = str(e.get("args", {}).get("name", ""))
            if re.search(r"gpu|device|stream", name, re.I) and not re.search(r"host|cpu", name, re.I):
                pids.add(e.get("pid"))
    return pids


def _union_us(intervals: list[tuple[float, float]]) -> float:
    total, end = 0.0, float("-inf")
    for a, b in sorted(intervals):
        if b <= end:
            continue
        total += b - max(a, end)
        end = b
    return total


def summarize_trace(trace: dict[str, Any] | list, top: int = 15) -> dict[str, Any]:
    """Device busy time and the heaviest kernels of a Chrome/Perfetto JSON trace.

    Kernel names are grouped after stripping trailing numbers (fusion.12 and fusion.40 are one
    group). -> {"busy_us", "span_us", "kernels", "top": [(name, total_us, count), ...]}.
    """
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    pids = _device_pids(events)
    spans = [e for e in events if e.get("ph") == "X" and e.get("pid") in pids and "dur" in e]
    by_name: dict[str, list[float]] = defaultdict(list)
    for e in spans:
        by_name[re.sub(r"[._]?\d+$", "", str(e.get("name", "?")))].append(float(e["dur"]))
    intervals = [(float(e["ts"]), float(e["ts"]) + float(e["dur"])) for e in spans]
    span = (max(b for _, b in intervals) - min(a for a, _ in intervals)) if intervals else 0.0
    ranked = sorted(((n, sum(d), len(d)) for n, d in by_name.items()), key=lambda t: -t[1])
    return {"busy_us": _union_us(intervals), "span_us": span, "kernels": len(spans), "top": ranked[:top]}


def summary_markdown(s: dict[str, Any], wall_s: float, iterations: int, title: str,
                     provenance: str | None = None) -> str:
    busy = s["busy_us"] / 1e6
    per_iteration = busy / max(iterations, 1)
    lines = [f"# Profile: {title}", "",
             *([f"- {provenance}"] if provenance else []),
             f"- wall time per iteration (untraced): {wall_s:.3f}s over {iterations} iteration(s)",
             # Tracing stretches the span, so busy/span understates how busy an untraced iteration is.
             f"- GPU busy (union of kernels) per iteration: {per_iteration:.3f}s, "
             f"{per_iteration / max(wall_s, 1e-12):.0%} of the untraced iteration; "
             f"{s['kernels'] / max(iterations, 1):,.0f} kernel launches per iteration, "
             f"{1e6 * per_iteration / max(s['kernels'] / max(iterations, 1), 1):.1f} us of GPU time each",
             f"- traced device span: {s['span_us'] / 1e6:.3f}s for {iterations} iteration(s), "
             f"busy {busy / max(s['span_us'] / 1e6, 1e-12):.0%} of it (tracing stretches it)",
             "", "| kernel group | device s | launches | share of busy |", "|---|---|---|---|"]
    for name, us, n in s["top"]:
        lines.append(f"| `{name[:90]}` | {us / 1e6:.3f} | {n:,} | {us / max(s['busy_us'], 1e-12):.0%} |")
    return "\n".join(lines) + "\n"


def profile_iterate(task: str, method: str, out: Path, iterations: int = 1, seeds: int = 1,
                    cache_dir: str | None = None, overrides: dict[str, Any] | None = None) -> Path:
    import jax

    from asabench import bench
    from asabench.trainer import make_train, seed_keys

    if cache_dir:
        bench.enable_compilation_cache(cache_dir)
    cfg = bench.bench_config(task, method, "paper", overrides)
    jax.config.update("jax_default_matmul_precision", cfg.matmul_precision)
    trainer = make_train(cfg)
    state = bench._block(trainer.init_seeds(seed_keys(range(seeds))))
    state, _ = bench._block(trainer.iterate(state, trainer.phase(0)))  # compiles
    t0 = time.perf_counter()
    for i in range(iterations):
        state, _ = bench._block(trainer.iterate(state, trainer.phase(i)))
    wall = (time.perf_counter() - t0) / iterations
    out.mkdir(parents=True, exist_ok=True)
    with jax.profiler.trace(str(out), create_perfetto_trace=True):
        for i in range(iterations):
            state, _ = bench._block(trainer.iterate(state, trainer.phase(i)))
    traces = sorted(out.rglob("*.trace.json.gz")) + sorted(out.rglob("perfetto_trace.json.gz"))
    if not traces:
        raise RuntimeError(f"no trace written under {out}")
    with gzip.open(traces[-1], "rt") as f:
        s = summarize_trace(json.load(f))
    md = out / "summary.md"
    from asabench import provenance

    md.write_text(summary_markdown(s, wall, iterations,
                                   f"{task} {method}, {seeds} seed(s), {jax.devices()[0].device_kind}, "
                                   f"config {cfg.hash()}",
                                   f"code {provenance.code_version()}, jax {jax.__version__}, paper scale"))
    return md


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m asabench.profiling", description=__doc__.split("\n")[0])
    p.add_argument("--task", required=True)
    p.add_argument("--method", default="ppo")
    p.add_argument("--out", required=True)
    p.add_argument("--iterations", type=int, default=1)
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--cache-dir", default=None)
    a = p.parse_args(argv)
    return print_written(lambda: profile_iterate(a.task, a.method, Path(a.out), a.iterations, a.seeds, a.cache_dir))


def print_written(write) -> int:
    """A tool's exit code: print the Markdown file `write()` returns (0), or one error line (2)."""
    try:
        print(Path(write()).read_text())
        return 0
    except (OSError, ValueError, KeyError, RuntimeError) as e:  # ConfigError is a ValueError
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
