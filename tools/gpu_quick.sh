#!/usr/bin/env bash
# Run (or continue) suites/quick.toml on an offline GPU machine, within one command's time limit.
#
#   carry: ["wheelhouse", "results/quick-carry"]       (the second folder only when continuing on a cold machine)
#   QUICK_MINUTES=9 ASABENCH_COMMIT=$(git rev-parse HEAD) bash tools/gpu_quick.sh
#
# Installs the wheelhouse (if any), unpacks a carried registry (results/quick-carry/
# registry.tar.gz.part*) unless a warm machine still has results/quick-gpu, then runs the stages
# train (QUICK_JOBS sweeps in parallel, at most QUICK_TRAIN_MINUTES), eval, attack (QUICK_JOBS in
# parallel) and eval again, each stopping cleanly at its deadline (runs pause at a checkpoint).
# Last it packs a copy of the registry (the one here stays whole) into $OUT/registry.tar.gz.part*
# (15 MB pieces, QUICK_CARRY_MB in all, by tools/pack_registry.py): one checkpoint per run, with
# training state only for runs not completed (needed to resume; ~9-15 MB per 3-seed
# PendulumSwingup group; the least advanced restart from 0 when over the limit). Copy those parts
# into results/quick-carry/ (git-ignored) here, with $OUT/jax-cache.tar (the newest compile-cache
# entries, in what the registry leaves of the limit), and carry that folder on the next call.
#
# Environment: QUICK_MINUTES (7.5), QUICK_JOBS (1), QUICK_TRAIN_MINUTES (6.5), QUICK_SUITE
# (suites/quick.toml), QUICK_RESULTS (results/quick-gpu), QUICK_CARRY_MB (what the
# checkout and wheelhouse leave of the 64 MiB a call carries), QUICK_AUTOTUNE (unset: XLA's
# autotuning; 0 turns it off, see below), ASABENCH_COMMIT (the commit to record; the machine's copy
# of .git may be stale).
set -uo pipefail
T0=$(date +%s)
REPO="$(cd "$(dirname "$0")/.." && pwd)"
cd "$REPO"
MINUTES="${QUICK_MINUTES:-7.5}"
SUITE="${QUICK_SUITE:-suites/quick.toml}"
RES="${QUICK_RESULTS:-$REPO/results/quick-gpu}"   # git-ignored: kept while the machine stays warm
SITE=/tmp/site
OUTDIR="${OUT:-/tmp/quick-out}"
mkdir -p "$OUTDIR" "$RES"
exec > >(tee -a "$OUTDIR/quick.log") 2>&1
stamp() { echo "[$(date +%H:%M:%S) +$(( $(date +%s) - T0 ))s] $*"; }
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
export ASABENCH_JAX_CACHE="${ASABENCH_JAX_CACHE:-/tmp/jax-cache}"
# XLA's autotuning is on unless QUICK_AUTOTUNE names a level (0 = off). Sessions 1 and 3 ran
# with it off (and session 3 with three workers): ~2.9M env steps/s in all. Session 6, autotuning
# on and one worker, trained at 7.3-8.6M, the bench's iteration rate (benchmarks/README.md).
if [ -n "${QUICK_AUTOTUNE:-}" ]; then
  export XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_autotune_level=$QUICK_AUTOTUNE"
fi
stamp "XLA_FLAGS=${XLA_FLAGS:-}"

if ls wheelhouse/*.whl >/dev/null 2>&1; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target "$SITE" --upgrade wheelhouse/*.whl \
    || { stamp "wheel install failed"; exit 3; }
else
  stamp "no wheelhouse/*.whl: using the packages already installed"
fi
export PYTHONPATH="$REPO:$SITE"
[ -z "${ASABENCH_COMMIT:-}" ] && [ -f wheelhouse/COMMIT ] && export ASABENCH_COMMIT="$(cat wheelhouse/COMMIT) (wheelhouse)"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv || true

# The compile cache of earlier calls, if carried: a resumed group, its evaluations and any program
# compiled before on this kind of card load instead of compiling (~30-40 s each). Entries of
# another card kind or XLA flags are simply never hit.
if [ -f results/quick-carry/jax-cache.tar ] && [ -z "$(ls -A "$ASABENCH_JAX_CACHE" 2>/dev/null)" ]; then
  mkdir -p "$ASABENCH_JAX_CACHE" && tar -xf results/quick-carry/jax-cache.tar -C "$ASABENCH_JAX_CACHE" \
    && stamp "unpacked $(ls "$ASABENCH_JAX_CACHE" | wc -l) carried compile-cache files"
fi
if [ -f "$RES/registry.sqlite" ]; then
  stamp "continuing the registry left on this (warm) machine"
elif ls results/quick-carry/registry.tar.gz.part* >/dev/null 2>&1; then
  stamp "unpacking the carried registry"
  cat results/quick-carry/registry.tar.gz.part* | tar -xzf - -C "$RES"
fi

# Stages in the order that gives the most findings per minute: protagonists, then the cheap
# evaluations (clean, co-trained adversaries, random noise, mass/damping), then fresh attackers,
# then the evaluations they unlock. Every stage stops cleanly at its deadline; rerun to carry on.
left() { python3 -c "import time; print(max(0.2, ($T0 + 60 * $MINUTES - time.time()) / 60))"; }
sweep() { python3 -m asabench.cli sweep "$SUITE" --results "$RES" --no-progress "$@"; }
stamp "sweep $SUITE for $MINUTES minutes in all"
# QUICK_JOBS sweeps can share the registry (each takes the next cell no other one holds), so that
# one compiles while another trains. They do not add throughput: on an H100 with autotuning off,
# three workers made 0.90-1.04M env steps/s each (session 3), 2.8M in all, as one worker alone
# did in session 1 (PPO 2.88M; benchmarks/README.md): the GPU is time-sliced between processes.
# More workers also leave more runs unfinished at a call's end, each carrying ~9-15 MB of state
# to the next call. One worker (session 6) kept the GPU at the bench's rate, hence 1.
JOBS="${QUICK_JOBS:-1}"
parallel_sweep() {  # stage, minutes
  local i pids=()
  for i in $(seq 1 "$JOBS"); do
    sweep --only "$1" --time-limit "$2" > "$OUTDIR/$1-$i.log" 2>&1 &
    pids+=($!); sleep 5
  done
  wait "${pids[@]}"
  for i in $(seq 1 "$JOBS"); do echo "--- $1 worker $i"; grep -E "completed|paused|skipped|steps/s|Error|error" "$OUTDIR/$1-$i.log" | tail -8; done
  # One file for all workers' logs: at most 8 files come back from $OUT, and the packed
  # registry and compile cache take up to three.
  for i in $(seq 1 "$JOBS"); do echo "=== $1 worker $i"; cat "$OUTDIR/$1-$i.log"; rm -f "$OUTDIR/$1-$i.log"; done >> "$OUTDIR/workers.log"
}
parallel_sweep train "$(python3 -c "print(min(${QUICK_TRAIN_MINUTES:-6.5}, $(left) - 1.5))")"; rc=0
stamp "train done"
sweep --only eval; stamp "eval rc=$?"
parallel_sweep attack "$(python3 -c "print(max(0.2, $(left) - 1.0))")"
stamp "attack done"
# A killed evaluation loses only the cells in flight (rows are written per batch).
timeout "$(python3 -c "print(int(max(5, 60 * $(left) - 25)))")" python3 -m asabench.cli sweep "$SUITE" \
  --results "$RES" --no-progress --only eval; stamp "eval rc=$?"
timeout 20 python3 -m asabench.cli sweep "$SUITE" --results "$RES" --no-progress --dry-run | tail -4
stamp "packing the registry"
# The next call's working tree may hold 64 MiB in all: the checkout's files that git does not
# ignore (results/reference included) and the wheelhouse travel too, so the registry gets what they
# leave, less a 2 MB margin. Over it, completed runs nothing left in the suite loads leave their
# weights behind (median seeds kept), then the least-advanced unfinished groups restart.
carry_mb() {
  python3 - <<'PY'
import os, subprocess
try:
    out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], capture_output=True, check=True).stdout
    files = [f for f in out.decode(errors="surrogateescape").split("\0") if f and not f.startswith("results/quick-carry/")]
    files += [os.path.join("wheelhouse", f) for f in (os.listdir("wheelhouse") if os.path.isdir("wheelhouse") else [])]
    used = sum(os.path.getsize(f) for f in files if os.path.isfile(f))
    print(f"{max(1.0, (64 * 2**20 - used) / 1e6 - 2):.1f}")
except Exception:  # no usable git here: a limit that has fitted beside this checkout so far
    print(20)
PY
}
LIMIT="${QUICK_CARRY_MB:-$(carry_mb)}"
[[ "$LIMIT" =~ ^[0-9]+([.][0-9]+)?$ ]] || LIMIT=20
stamp "carry limit for the registry: $LIMIT MB"
python3 tools/pack_registry.py "$RES" "$OUTDIR" --limit-mb "$LIMIT" --suite "$SUITE" || rc=$?
# What the registry leaves of the limit carries the newest compile-cache entries (one file each,
# already compressed by JAX), so that the next cold machine need not compile them again.
rm -f "$OUTDIR/jax-cache.tar"   # a tar of an earlier pass would travel beside the new parts
python3 - "$ASABENCH_JAX_CACHE" "$OUTDIR" "$LIMIT" <<'PY' || true
import sys, tarfile
from pathlib import Path
cache, out, limit = Path(sys.argv[1]), Path(sys.argv[2]), float(sys.argv[3]) * 1e6
room = limit - sum(p.stat().st_size for p in out.glob("registry.tar.gz.part*")) - 1e6
files = sorted((p for p in cache.glob("*") if p.is_file()), key=lambda p: -p.stat().st_mtime)
keep, used = [], 0
for p in files:
    if used + p.stat().st_size <= min(room, 15e6):
        keep.append(p); used += p.stat().st_size
if keep:
    with tarfile.open(out / "jax-cache.tar", "w") as tar:
        for p in keep:
            tar.add(p, arcname=p.name)
    if (out / "jax-cache.tar").stat().st_size > min(room, 15e6):  # tar's headers on top of the files
        (out / "jax-cache.tar").unlink(); keep, used = [], 0
print(f"compile cache: {len(keep)} of {len(files)} files ({used / 1e6:.1f} MB) packed into {out}/jax-cache.tar"
      if keep else f"compile cache: no room beside the registry for any of its {len(files)} files")
PY
ls -la "$OUTDIR"
stamp "done"
exit $rc
