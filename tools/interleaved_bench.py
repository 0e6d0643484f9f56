"""Compare training speed between methods and code versions on a noisy machine, interleaved.

    python tools/interleaved_bench.py --task CheetahRun --methods ppo,asa --trees .,/tmp/old --rounds 5

On a shared 2-core CPU the speed drifts by tens of percent over minutes, so rows timed one after
another (as `asabench bench`'s `ours` rows are) can differ by more than the effect being measured.
Within one code version, `asabench bench --parts interleaved` times the methods the same way in the
harness's own results file; this tool is for comparing code versions against each other. Here
every (tree, method) program is compiled once in a warm worker process per tree, and then the
timed rounds go round-robin over all of them: round r times each program for --seconds, in turn
(odd rounds in reverse order). Drift then hits every program alike. The table gives each program's median env steps/s over the
rounds, its spread (min..max), and its ratio to the first method of the same tree, as a median of
per-round ratios (each from two timings a few seconds apart).

A tree is a checkout (e.g. `git worktree add /tmp/old <commit>`); its `asabench` is imported from
there, at the bench's scale (`--scale cpu` by default). Nothing is written unless --out is given
(a JSON of every timing, with each tree's commit).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

WORKER = r"""
import json, sys, time
tree, task, scale, methods = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4].split(",")
sys.path.insert(0, tree)
import asabench
if not asabench.__file__.startswith(tree):
    raise SystemExit(f"asabench came from {asabench.__file__}, not {tree}")
from asabench import bench
progs, live = bench._Programs(), {}
for m in methods:
    cfg = bench.bench_config(task, m, scale)
    if hasattr(bench, "_set_precision"):
        bench._set_precision(cfg)
    trainer = progs.trainer(cfg)
    from asabench.trainer import seed_keys  # one seed, as the bench's x1 rows
    state = bench._block(trainer.init_seeds(seed_keys([0])))
    state, _ = bench._block(trainer.iterate(state, trainer.phase(0)))
    live[m] = [trainer, state, 1, cfg.env_steps_per_iteration]
import jax
d = jax.devices()[0]
print(json.dumps({"ready": methods, "device": f"{len(jax.devices())} x {d.device_kind} ({d.platform})"}), flush=True)
for line in sys.stdin:
    m, seconds = line.split()
    trainer, state, i, per_iter = live[m]
    t0, n = time.perf_counter(), 0
    while time.perf_counter() - t0 < float(seconds):
        state, _ = bench._block(trainer.iterate(state, trainer.phase(i)))
        i, n = i + 1, n + 1
    live[m][1:3] = [state, i]
    print(json.dumps({"method": m, "sps": per_iter * n / (time.perf_counter() - t0), "iters": n}), flush=True)
"""


def _commit(tree: Path) -> str:
    out = subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    # Only the package is timed, so only its changes make the version "+wip".
    dirty = subprocess.run(["git", "-C", str(tree), "status", "--porcelain", "--untracked-files=no", "--", "asabench"],
                           capture_output=True, text=True).stdout.strip()
    return (out.stdout.strip() or "unknown") + ("+wip" if dirty else "")


def _machine(devices: set[str]) -> str:
    """The host's CPU model and core count, and the JAX device(s) the workers timed on."""
    import os

    cpu = "unknown CPU"
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"host {cpu}, {os.cpu_count()} cores; JAX device {', '.join(sorted(devices))}"


def _check(args, methods: list[str], trees: list[Path]) -> str | None:
    """What is wrong with the request, in one line (None if nothing), before any worker compiles."""
    for t in trees:
        if not (t / "asabench" / "__init__.py").is_file():
            return f"{t} is not an asabench checkout (no asabench/__init__.py)"
    if args.rounds < 1 or not args.seconds > 0:
        return f"--rounds must be at least 1 and --seconds positive (got {args.rounds}, {args.seconds:g})"
    if not methods or not trees:
        return "--methods and --trees each need at least one entry"
    sys.path.insert(0, str(trees[0]))
    from asabench.config import ConfigError
    from asabench.methods import get_method
    from asabench.tasks import check_task

    try:
        check_task(args.task)
        for m in methods:
            get_method(m)
    except ConfigError as e:
        return str(e)
    return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="PendulumSwingup")
    ap.add_argument("--methods", default="ppo,asa", help="comma-separated; the first is each tree's ratio anchor")
    ap.add_argument("--trees", default=str(Path(__file__).resolve().parents[1]),
                    help="comma-separated checkouts to compare (default: the one this tool is in)")
    ap.add_argument("--scale", default="cpu", choices=("cpu", "paper"))
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=3.0, help="timed seconds per program per round")
    ap.add_argument("--out", type=Path, help="write every timing to this JSON file")
    args = ap.parse_args(argv)
    methods = [m for m in args.methods.split(",") if m]
    trees = [Path(t).resolve() for t in args.trees.split(",") if t]
    problem = _check(args, methods, trees)
    if problem:
        print(f"interleaved_bench: {problem}", file=sys.stderr)
        return 2
    workers = {t: subprocess.Popen([sys.executable, "-c", WORKER, str(t), args.task, args.scale, ",".join(methods)],
                                   stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True) for t in trees}
    try:
        devices = {}
        for t, w in workers.items():  # compiles run in parallel; the timing does not start until all are ready
            line = w.stdout.readline()
            if not line:
                raise SystemExit(f"the worker for {t} exited before it was ready (see its error above)")
            devices[str(t)] = json.loads(line)["device"]
        timings = []
        order = [(t, w, m) for t, w in workers.items() for m in methods]
        for r in range(args.rounds):
            # Odd rounds go backwards, so a drift within a round does not always favour the same program.
            for t, w, m in (order if r % 2 == 0 else order[::-1]):
                w.stdin.write(f"{m} {args.seconds}\n")
                w.stdin.flush()
                got = json.loads(w.stdout.readline())
                timings.append({"round": r, "tree": str(t), "method": m, "sps": got["sps"], "iters": got["iters"]})
                print(f"round {r}  {t.name or t}  {m}: {got['sps']:,.0f} env steps/s ({got['iters']} iterations)",
                      file=sys.stderr, flush=True)
    finally:
        for w in workers.values():
            w.stdin.close()
            try:
                w.wait(timeout=60)
            except subprocess.TimeoutExpired:  # still compiling after another worker failed
                w.kill()
    commits = {str(t): _commit(t) for t in trees}
    machine = _machine(set(devices.values()))
    print(f"\n{args.task}, scale {args.scale}: {args.rounds} interleaved rounds of {args.seconds:g} s per program; "
          f"{machine}\n")
    print("| tree (commit) | method | median env steps/s | min..max | vs " + methods[0] + " (median of rounds) |")
    print("|---|---|---|---|---|")
    for t in trees:
        by = {m: [x["sps"] for x in timings if x["tree"] == str(t) and x["method"] == m] for m in methods}
        for m in methods:
            ratio = statistics.median(a / b for a, b in zip(by[m], by[methods[0]]))
            print(f"| {t.name} ({commits[str(t)]}) | {m} | {statistics.median(by[m]):,.0f} | "
                  f"{min(by[m]):,.0f}..{max(by[m]):,.0f} | {ratio:.2f}x |")
    if args.out:
        args.out.write_text(json.dumps({"task": args.task, "scale": args.scale, "rounds": args.rounds, "machine": machine,
                                        "seconds": args.seconds, "commits": commits, "timings": timings,
                                        "when": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
