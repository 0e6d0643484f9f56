#!/usr/bin/env bash
# Time CI as it runs after a stop: `.ci/run` on a fresh clone of this repository's HEAD, printing
# how long each stage took and the test summary, so that the README's CI times have a file behind
# them (tools/record.sh ci -- tools/time_ci.sh). The compilation cache CI keeps between runs
# (~/.cache/asabench/jax-ci) is used as CI uses it; pass --cold to start it empty.
set -uo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
if [ "${1:-}" = "--cold" ]; then export ASABENCH_JAX_CACHE="$work/jax-cache"; fi
git clone -q "$repo" "$work/clone" || exit 2
cd "$work/clone"
cache="${ASABENCH_JAX_CACHE:-$HOME/.cache/asabench/jax-ci}"
echo "clone of $(git rev-parse --short HEAD); compilation cache: $cache ($( [ -d "$cache" ] && echo "as earlier runs left it" || echo "empty: a cold run" ))"
start=$(date +%s)
.ci/run > "$work/ci.log" 2>&1
rc=$?
end=$(date +%s)
echo
echo "| stage | minutes |"
echo "|---|---|"
# The tests' time is the one pytest reports; the whole is this script's wall time around .ci/run.
tests_s=$(grep -Eo "in [0-9.]+s \([0-9:]+\)" "$work/ci.log" | tail -1 | grep -Eo "[0-9.]+s" | head -1 | tr -d s)
tests_min=$(awk -v s="${tests_s:-0}" 'BEGIN { printf "%.1f", s / 60 }')
all_min=$(awk -v s="$((end - start))" 'BEGIN { printf "%.1f", s / 60 }')
echo "| tests (the time pytest reports) | $tests_min |"
echo "| all of .ci/run (install, tests, smoke sweep and report, report check) | $all_min |"
echo
grep -E "(passed|failed).* in [0-9.]+s" "$work/ci.log" | tail -1
echo ".ci/run exit code: $rc"
cp "$work/ci.log" "${CI_LOG_COPY:-/tmp/time_ci.log}" 2>/dev/null || true
exit $rc
