#!/usr/bin/env bash
# Run a measuring command and store what it printed with where it ran, so that a number quoted in
# a README has a file behind it: benchmarks/results/<date>-<machine>-<name>.md.
#
#   tools/record.sh compile-probe-CheetahRun -- python tools/compile_probe.py --task CheetahRun --seeds 1,2,5
#
# The file starts with the date, the machine (CPU model and cores, GPUs if any), the commit
# (with -dirty if the tree has changes) and the command, then holds the command's stdout; its
# stderr goes to benchmarks/results/logs/<date>-<machine>-<name>.log (kept if not empty). Exits with the command's code.
set -uo pipefail
[ $# -ge 3 ] && [ "$2" = "--" ] || { echo "usage: tools/record.sh NAME -- COMMAND..." >&2; exit 2; }
name="$1"; shift 2
cd "$(dirname "$0")/.."
day="$(date -u +%F)"
cpu="$(lscpu 2>/dev/null | sed -n 's/^Model name: *//p' | head -1)"
gpu="$(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | sort | uniq -c | sed 's/^ *//' | paste -sd, -)"
machine="$([ -n "$gpu" ] && echo gpu || echo cpu)"
commit="${ASABENCH_COMMIT:-$(git rev-parse --short HEAD 2>/dev/null)$(git diff --quiet HEAD 2>/dev/null || echo -dirty)}"
out="benchmarks/results/$day-$machine-$name.md"
log="benchmarks/results/logs/$day-$machine-$name.log"
mkdir -p "$(dirname "$log")"
{
  echo "# $name"
  echo
  echo "- date: $(date -u '+%F %H:%M UTC')"
  echo "- machine: ${cpu:-unknown CPU}, $(nproc) cores${gpu:+; GPUs: $gpu}"
  echo "- commit: $commit"
  echo "- command: \`$*\`"
  echo
} > "$out"
start=$(date +%s)
"$@" >> "$out" 2> "$log"
rc=$?
printf '\n- wall: %ss, exit code %s\n' "$(( $(date +%s) - start ))" "$rc" >> "$out"
[ -s "$log" ] || rm -f "$log"  # nothing on stderr: no log to keep
echo "$out ($(( $(date +%s) - start ))s, rc $rc)"
exit $rc
