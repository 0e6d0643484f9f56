#!/usr/bin/env bash
# Issue 43's ablation on an offline GPU machine, across 10-minute commands: train the arms in
# priority order, each 10 seeds of PendulumSwingup at eta = kappa = 0.05 and 2e8 steps, then
# evaluate them clean and pack each arm's registry for the next call.
#
#   carry: ["wheelhouse"] (+ "results/stability-carry" when continuing on a cold machine)
#   STAB_MINUTES=9 ASABENCH_COMMIT=$(git rev-parse HEAD) bash tools/gpu_stability.sh
#
# An arm is SUITE:METHOD; its results folder is results/<suite name>-gpu (one folder per suite:
# the report pools cells by task, method and budget, not by config). Arms that do not finish
# before the deadline pause at a checkpoint and resume on the next call (from the folder left on a
# warm machine, or from the carried parts in results/stability-carry/<suite name>/).
#
# Environment: STAB_MINUTES (9), STAB_ARMS (the order below), STAB_RESULTS (where the results
# folders live: results/, or a folder outside a carried copy of the tree, which a call replaces),
# ASABENCH_COMMIT.
set -uo pipefail
T0=$(date +%s)
REPO="$(cd "$(dirname "$0")/.." && pwd)"
cd "$REPO"
MINUTES="${STAB_MINUTES:-9}"
ARMS="${STAB_ARMS:-stability:asa stability-tanh:asa stability-sum:asa stability:nhybrid stability-tanh:nhybrid stability:ppo stability-tanh:ppo}"
OUTDIR="${OUT:-/tmp/stability-out}"
RESROOT="${STAB_RESULTS:-results}"
mkdir -p "$OUTDIR"
exec > >(tee -a "$OUTDIR/stability.log") 2>&1
stamp() { echo "[$(date +%H:%M:%S) +$(( $(date +%s) - T0 ))s] $*"; }
left_s() { echo $(( T0 + ${MINUTES%.*} * 60 - $(date +%s) )); }
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
export ASABENCH_JAX_CACHE="${ASABENCH_JAX_CACHE:-/tmp/jax-cache}"
SITE=/tmp/site
if [ ! -d "$SITE/mujoco_playground" ] && ls wheelhouse/*.whl >/dev/null 2>&1; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target "$SITE" --upgrade wheelhouse/*.whl \
    || { stamp "wheel install failed"; exit 3; }
fi
export PYTHONPATH="$REPO:$SITE"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv || true
stamp "arms: $ARMS"

for arm in $ARMS; do
  suite="${arm%%:*}"; method="${arm##*:}"
  res="$RESROOT/$suite-gpu"
  if [ ! -f "$res/registry.sqlite" ] && ls "results/stability-carry/$suite/registry.tar.gz.part"* >/dev/null 2>&1; then
    mkdir -p "$res" && cat "results/stability-carry/$suite/registry.tar.gz.part"* | tar -xzf - -C "$res" \
      && stamp "unpacked the carried registry of $suite"
  fi
  budget=$(( $(left_s) - 75 ))   # what packing and the margin need
  if [ "$budget" -lt 60 ]; then stamp "no time left for $arm"; continue; fi
  b=0.05; eta=$b; kappa=$b; [ "$method" = "ppo" ] && { eta=0; kappa=0; }
  stamp "train $arm for at most ${budget}s"
  python3 -m asabench.cli train --config "suites/$suite.toml" --env PendulumSwingup --method "$method" \
    --eta "$eta" --kappa "$kappa" --seeds 0-9 --results "$res" --resume --no-progress \
    --time-limit "$(python3 -c "print($budget / 60)")" 2>&1 | grep -vE "Failed to import warp|^\s*$" | tail -25
  stamp "train $arm rc=${PIPESTATUS[0]}"
done

for res in "$RESROOT"/stability*-gpu; do
  name="$(basename "$res" -gpu)"
  [ -f "$res/registry.sqlite" ] || continue
  python3 -m asabench.cli ls --results "$res" 2>&1 | tail -12
  python3 tools/pack_registry.py "$res" "$OUTDIR/$name" --limit-mb 15 --part-mb 15 --suite "suites/$name.toml" \
    || stamp "packing $res failed"
done
ls -laR "$OUTDIR"
stamp "done"
