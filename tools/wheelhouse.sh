#!/usr/bin/env bash
# Build ./wheelhouse: every wheel the GPU machine lacks (CPython 3.12, manylinux x86_64), plus
# asabench's own wheel, so that tools/gpu_bench.sh can install with no registry access:
#
#   python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir \
#       --target /tmp/site wheelhouse/*.whl && export PYTHONPATH=/tmp/site
#
# The GPU image already has jax (0.11.2, CUDA), jaxlib, flax, optax, orbax-checkpoint, numpy,
# scipy, pandas, matplotlib, rich, typer, pillow, etils, absl-py, lxml and tqdm (and their own
# dependencies, e.g. PyYAML via flax). Never put jax/jaxlib/flax/optax/numpy in here: they would
# shadow the image's CUDA build.
#
# The set below is what `mujoco_playground`, `mujoco_playground.wrapper`,
# `brax.training.agents.ppo.{train,networks}` and `asabench` import (checked by blocking every
# other module; see benchmarks/README.md). Versions pin what /work/main/.venv runs.
# Left out on purpose: warp-lang (149 MB; MJX prints "Failed to import warp" and the JAX backend
# works), glfw/PyOpenGL/mujoco-studio (viewer only), flask/jinja2 (brax's HTML viewer only),
# IPython (mediapy imports it lazily).
#
# Usage: tools/wheelhouse.sh [DEST]   (default ./wheelhouse; needs pip and registry access)
set -euo pipefail

cd "$(dirname "$0")/.."
DEST="${1:-wheelhouse}"
PY="${PYTHON:-.venv/bin/python}"
[ -x "$PY" ] || PY=python3
mkdir -p "$DEST"
rm -f "$DEST"/*.whl

PLAT=(--platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64
      --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64)
COMMON=(--no-deps --only-binary=:all: --python-version 3.12 --implementation cp
        --disable-pip-version-check -q -d "$DEST")

# Binary (platform-specific) wheels.
BINARY=(
  "mujoco-core==4.0.1"
)
# Pure-Python wheels (py3-none-any) or wheels that are platform-specific only in name.
PURE=(
  "mujoco==4.0.1"
  "mujoco-mjx==3.17.0"
  "playground==0.2.0"
  "brax==0.14.2"
  "ml-collections==1.1.0"
  "mediapy==1.2.7"
  "trimesh==5.2.5"
  "jaxopt==0.8.5"
  "tensorboardX==2.6.5"
)

for req in "${BINARY[@]}"; do
  echo "download $req"
  "$PY" -m pip download "${COMMON[@]}" "${PLAT[@]}" "$req"
done
for req in "${PURE[@]}"; do
  echo "download $req"
  # Try as a pure wheel first, then as a manylinux one (mujoco ships per-platform wheels).
  "$PY" -m pip download "${COMMON[@]}" --platform any "$req" 2>/dev/null \
    || "$PY" -m pip download "${COMMON[@]}" "${PLAT[@]}" "$req"
done

echo "build asabench wheel"
had_build=0; [ -e build ] && had_build=1
# An isolated build fetches setuptools/wheel from the registry; offline, fall back to the
# interpreter's own setuptools (needs the `wheel` package there).
"$PY" -m pip wheel -q --no-deps --disable-pip-version-check -w "$DEST" . \
  || "$PY" -m pip wheel -q --no-deps --no-build-isolation --disable-pip-version-check -w "$DEST" .
[ "$had_build" = 0 ] && rm -rf build   # setuptools' scratch directory, if this script made it

# Record the source commit: the GPU machine's copy of the tree has no .git.
commit="$(git rev-parse --short HEAD 2>/dev/null || echo unknown)"
if [ "$commit" != unknown ] && ! git diff --quiet HEAD -- asabench 2>/dev/null; then
  commit="${commit}+dirty"
fi
echo "$commit" > "$DEST/COMMIT"

# Refuse anything that would shadow the GPU image's own builds.
for bad in jax jaxlib flax optax numpy scipy; do
  if ls "$DEST"/${bad}-[0-9]*.whl >/dev/null 2>&1; then
    echo "error: $DEST contains a $bad wheel; the GPU image brings its own" >&2
    exit 1
  fi
done

echo
ls -l "$DEST"
total_kb=$(du -sk "$DEST" | cut -f1)
echo "total: $((total_kb / 1024)) MiB ($total_kb KiB) in $(ls "$DEST"/*.whl | wc -l) wheels; commit $commit"
if [ "$total_kb" -gt $((50 * 1024)) ]; then
  echo "warning: the wheelhouse is over 50 MiB" >&2
fi
