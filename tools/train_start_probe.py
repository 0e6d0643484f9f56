"""What compiling a training run's programs side by side would save over jit's one-after-another.

    python tools/train_start_probe.py --task CheetahRun --scale cpu
    python tools/train_start_probe.py --task CheetahRun --scale paper --seeds 5 --repeats 1

A `train` command compiles three programs before its first iteration: init (with the reset, which
is long for CheetahRun), the clean evaluation and the iteration. jit compiles each at its first
call, one after another. This compiles them one after another and side by side
(`compiling.compile_together`), alternating the order `--repeats` times, in one process, with
JAX's persistent compilation cache off. Each pass traces and lowers them afresh (timed apart: the
tracing is the same either way). The ratio says whether compiling a run's programs together
(a `Trainer.precompile`, written once and not merged: benchmarks/README.md) is worth having on
this machine.
"""

from __future__ import annotations

import argparse
import os
import time


def _lowered(task: str, method: str, scale: str, seeds: int):
    import jax

    from asabench import runner
    from asabench.bench import bench_config
    from asabench.evaluation import _shapes
    from asabench.trainer import make_train, seed_keys

    cfg = bench_config(task, method, scale, {})
    trainer = make_train(cfg)
    keys = seed_keys(range(seeds))
    init = trainer.init_seeds.lower(keys)
    state = _shapes(init.out_info)
    return [("init", init), ("evaluate", trainer.evaluate.lower(state, runner._eval_keys(range(seeds), 0))),
            ("iterate", trainer._iterate.lower(*trainer.iterate_args(state, 0)))], jax.devices()[0].device_kind


def probe(task: str, method: str, scale: str, seeds: int, repeats: int) -> dict:
    import jax

    from asabench.compiling import compile_together

    jax.config.update("jax_enable_compilation_cache", False)  # a cache hit would time a load, not a compile
    serial, together, each, lower_s = [], [], {}, []
    for r in range(repeats):
        for mode in (("serial", "together") if r % 2 == 0 else ("together", "serial")):
            # Traced and lowered afresh each time: JAX keeps traces, lowerings and executables in
            # memory, and a second compile of the same lowering would be a lookup.
            jax.clear_caches()
            t = time.perf_counter()
            programs, device = _lowered(task, method, scale, seeds)
            lower_s.append(time.perf_counter() - t)
            t = time.perf_counter()
            if mode == "serial":
                for name, low in programs:
                    s = time.perf_counter()
                    low.compile()
                    each.setdefault(name, []).append(time.perf_counter() - s)
                serial.append(time.perf_counter() - t)
            else:
                compile_together([low for _, low in programs])
                together.append(time.perf_counter() - t)
            print(f"repeat {r + 1} {mode}: {time.perf_counter() - t:.1f}s", flush=True)
    return {"device": device, "lower_s": lower_s, "serial": serial, "together": together,
            "each": {k: min(v) for k, v in each.items()}}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="CheetahRun")
    ap.add_argument("--method", default="asa")
    ap.add_argument("--scale", default="cpu", choices=("cpu", "paper"))
    ap.add_argument("--seeds", type=int, default=1, help="vmapped seeds the programs are built for")
    ap.add_argument("--repeats", type=int, default=2, help="pairs of compiles, the order alternating")
    a = ap.parse_args(argv)
    if a.seeds < 1 or a.repeats < 1:
        ap.error(f"--seeds and --repeats take counts of 1 or more (got {a.seeds}, {a.repeats})")
    from asabench.config import ConfigError

    try:
        r = probe(a.task, a.method, a.scale, a.seeds, a.repeats)
    except ConfigError as e:  # an unknown task or method: say which names are valid
        ap.exit(2, f"train_start_probe: {e}\n")
    best_serial, best_together = min(r["serial"]), min(r["together"])
    print(f"\n{a.task} {a.method}, scale {a.scale}, {a.seeds} seed(s), on {r['device']}, {os.cpu_count()} CPU "
          f"cores; XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}; tracing and lowering "
          f"{', '.join(f'{x:.1f}' for x in r['lower_s'])}s (not in the times below)\n")
    print("| compiles | best of %d (s) | all (s) |\n|---|---|---|" % a.repeats)
    for name, s in r["each"].items():
        print(f"| {name} alone | {s:.1f} | |")
    print(f"| one after another | {best_serial:.1f} | {', '.join(f'{x:.1f}' for x in r['serial'])} |")
    print(f"| side by side | {best_together:.1f} | {', '.join(f'{x:.1f}' for x in r['together'])} |")
    print(f"\nside by side / one after another: {best_together / best_serial:.2f}x the time")


if __name__ == "__main__":
    main()
