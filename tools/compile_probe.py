"""How a method's `iterate` program's compile time grows with the number of vmapped seeds.

    python tools/compile_probe.py --task CheetahRun --scale cpu --seeds 1,2,5
    XLA_FLAGS=--xla_gpu_autotune_level=0 python tools/compile_probe.py --task CheetahRun --scale paper

For each K it lowers and compiles `Trainer._iterate` (the seed-vmapped training iteration) at K
seeds with JAX's ahead-of-time API, so the times are tracing+lowering and XLA's compile alone: no
execution, and JAX's persistent compilation cache switched off. It prints one line per K with the
optimised program's instruction count, then a Markdown table. benchmarks/README.md quotes it.
"""

from __future__ import annotations

import argparse
import os
import re
import time


def probe(task: str, method: str, scale: str, seeds: list[int]) -> list[dict]:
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
        rows.append({"seeds": k, "lower_s": t1 - t0, "compile_s": t2 - t1, "hlo_instructions": ops,
                     "device": jax.devices()[0].device_kind})
        print(f"K={k}: lower {t1 - t0:.1f}s, XLA compile {t2 - t1:.1f}s, {ops} optimised HLO instructions",
              flush=True)
        del state, compiled
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="CheetahRun")
    ap.add_argument("--method", default="asa")
    ap.add_argument("--scale", default="cpu", choices=("cpu", "paper"))
    ap.add_argument("--seeds", default="1,2,5", help="comma-separated K values")
    a = ap.parse_args(argv)
    from asabench.config import ConfigError

    try:
        seeds = [int(k) for k in a.seeds.split(",")]
        if min(seeds) < 1:
            raise ValueError
    except ValueError:
        ap.error(f"--seeds takes positive integers separated by commas (got {a.seeds!r})")
    try:
        rows = probe(a.task, a.method, a.scale, seeds)
    except ConfigError as e:  # an unknown task or method: say which names are valid
        ap.exit(2, f"compile_probe: {e}\n")
    print(f"\n{a.task} {a.method} iterate, scale {a.scale}, on {rows[0]['device']}; "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}\n")
    print("| seeds | lower_s | compile_s | vs K=first | optimised HLO instructions |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['seeds']} | {r['lower_s']:.1f} | {r['compile_s']:.1f} | "
              f"{r['compile_s'] / rows[0]['compile_s']:.2f}x | {r['hlo_instructions']:,} |")


if __name__ == "__main__":
    main()
