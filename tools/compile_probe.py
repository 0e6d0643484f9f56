"""How a method's `iterate` program's compile time grows with the number of vmapped seeds.

    python tools/compile_probe.py --task CheetahRun --scale cpu --seeds 1,2,5
    XLA_FLAGS=--xla_gpu_autotune_level=0 python tools/compile_probe.py --task CheetahRun --scale paper
    python tools/compile_probe.py --task PendulumSwingup --scale paper --seeds 1,2 --iterations 3

For each K it lowers and compiles `Trainer._iterate` (the seed-vmapped training iteration) at K
seeds with JAX's ahead-of-time API, so the times are tracing+lowering and XLA's compile alone: no
execution, and JAX's persistent compilation cache switched off. It prints one line per K with the
optimised program's instruction count, then a Markdown table. benchmarks/README.md quotes it.

With --iterations N it also runs each compiled program once untimed and then N times, and reports
training env steps/s (all K seeds together), so that a compiler flag's cost in speed is measured
beside what it saves in compile time, in the same process.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import time


def _steps_per_s(trainer, compiled, state, iterations: int, k: int) -> float:
    import jax

    state, _ = jax.block_until_ready(compiled(*trainer.iterate_args(state, 0)))  # the allocator grows here
    t0 = time.perf_counter()
    for _ in range(iterations):
        state, _ = compiled(*trainer.iterate_args(state, 0))
    jax.block_until_ready(state)
    return k * trainer.cfg.env_steps_per_iteration * iterations / (time.perf_counter() - t0)


def probe(task: str, method: str, scale: str, seeds: list[int], iterations: int = 0) -> list[dict]:
    import jax

    from asabench.bench import bench_config
    from asabench.bench_measure import init_states
    from asabench.trainer import make_train

    jax.config.update("jax_enable_compilation_cache", False)  # a cache hit would time a load, not a compile
    cfg = bench_config(task, method, scale, {})
    trainer = make_train(cfg)
    rows = []
    for k in seeds:
        state = init_states(trainer, k)
        t0 = time.perf_counter()
        lowered = trainer._iterate.lower(*trainer.iterate_args(state, 0))
        t1 = time.perf_counter()
        compiled = lowered.compile()
        t2 = time.perf_counter()
        ops = len(re.findall(r"^\s+\S+ = ", compiled.as_text(), re.M))
        sps = _steps_per_s(trainer, compiled, state, iterations, k) if iterations else float("nan")
        rows.append({"seeds": k, "lower_s": t1 - t0, "compile_s": t2 - t1, "hlo_instructions": ops,
                     "env_steps_per_s": sps, "device": jax.devices()[0].device_kind})
        print(f"K={k}: lower {t1 - t0:.1f}s, XLA compile {t2 - t1:.1f}s, {ops} optimised HLO instructions"
              + (f", {sps:,.0f} env steps/s over {iterations} iteration(s)" if iterations else ""), flush=True)
        del state, compiled
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="CheetahRun")
    ap.add_argument("--method", default="asa")
    ap.add_argument("--scale", default="cpu", choices=("cpu", "paper"))
    ap.add_argument("--seeds", default="1,2,5", help="comma-separated K values")
    ap.add_argument("--iterations", type=int, default=0,
                    help="also time this many iterations of each program (after one untimed), in env steps/s")
    a = ap.parse_args(argv)
    from asabench.config import ConfigError

    try:
        seeds = [int(k) for k in a.seeds.split(",")]
        if min(seeds) < 1:
            raise ValueError
    except ValueError:
        ap.error(f"--seeds takes positive integers separated by commas (got {a.seeds!r})")
    if a.iterations < 0:
        ap.error(f"--iterations takes a count of 0 or more (got {a.iterations})")
    try:
        rows = probe(a.task, a.method, a.scale, seeds, a.iterations)
    except ConfigError as e:  # an unknown task or method: say which names are valid
        ap.exit(2, f"compile_probe: {e}\n")
    print(f"\n{a.task} {a.method} iterate, scale {a.scale}, on {rows[0]['device']}; "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}\n")
    print("| seeds | lower_s | compile_s | vs K=first | optimised HLO instructions | env steps/s |\n"
          "|---|---|---|---|---|---|")
    for r in rows:
        sps = "not timed" if math.isnan(r["env_steps_per_s"]) else f"{r['env_steps_per_s']:,.0f}"
        print(f"| {r['seeds']} | {r['lower_s']:.1f} | {r['compile_s']:.1f} | "
              f"{r['compile_s'] / rows[0]['compile_s']:.2f}x | {r['hlo_instructions']:,} | {sps} |")


if __name__ == "__main__":
    main()
