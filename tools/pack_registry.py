"""Pack a registry for carrying to the next GPU call: registry.tar.gz.part* of at most LIMIT MB in all.

    python tools/pack_registry.py RESULTS OUTDIR [--limit-mb 20] [--part-mb 15] [--suite FILE]

RESULTS itself is left as it is (a warm machine goes on from it); a copy is pruned and packed.
The copy keeps, per run, one checkpoint: for a completed run its latest policy (no training
state), and for an unfinished run group (the seeds of one cell, which resume together from an
iteration they all hold) the latest iteration every seed holds, with its training state.

A device call carries at most 64 MiB, the checkout and the wheelhouse included, so when the pack
is over the limit it sheds, in this order:
1. with --suite, the policies of completed runs that nothing left in the suite loads (no attacker
   still to train against them, no evaluation cell still to fill) and that tools/ship_reference.py
   would not ship either (not a protagonist group's median seed, nor an attacker of one). The run
   stays completed with all its curves and evaluations; only its weights stay behind;
2. the checkpoints and curves of the least-advanced unfinished groups, which are marked to
   restart from step 0 (a group with no common iteration goes first: it could not resume anyway).
Unfinished rows are marked not running, so the next machine does not wait for a dead process's
heartbeat to go stale. Completed runs' rows, curves and all evaluations are never dropped; if
what is left still exceeds the limit, this fails.
"""

from __future__ import annotations

import argparse
import shutil
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # ship_reference's median-seed rule
from asabench.registry import group_of  # noqa: E402  (this script runs from a checkout)
from asabench.checkpoint import DESCRIPTION, complete_checkpoints  # noqa: E402
from ship_reference import _size  # noqa: E402

NOT_CARRIED = ("policy not carried between GPU calls: nothing left in the suite loads it, "
               "and the median seed's is kept")
RESTARTED = "checkpoint dropped to fit the device carry; the next sweep trains it from step 0"
INTERRUPTED = "interrupted (packed for the next call); resumes from its last checkpoint"


def _complete(run_dir: Path) -> dict[int, Path]:
    """Complete checkpoints by iteration (the folder name)."""
    return {int(p.name): p for p in complete_checkpoints(run_dir) if p.name.isdigit()}


def _copy(src: Path, dst: Path) -> sqlite3.Connection:
    """dst/registry.sqlite (a consistent backup, journal in the file) and dst/runs."""
    dst.mkdir(parents=True)
    con = sqlite3.connect(dst / "registry.sqlite")
    with sqlite3.connect(src / "registry.sqlite") as s:
        s.backup(con)
    con.execute("PRAGMA journal_mode=DELETE")
    if (src / "runs").is_dir():
        shutil.copytree(src / "runs", dst / "runs")
    else:
        (dst / "runs").mkdir()
    return con


def _reset(con: sqlite3.Connection, root: Path, run_ids: list[str], message: str) -> None:
    # The registry first: a failure here leaves the checkpoints, and the runs still resumable.
    now = time.time()
    segments = con.execute("select 1 from sqlite_master where type='table' and name='run_segments'").fetchone()
    for run_id in run_ids:
        con.execute("delete from curves where run_id=?", (run_id,))  # a retrained run must not show old points
        if segments:  # nor the code versions and devices of training that no longer exists
            con.execute("delete from run_segments where run_id=?", (run_id,))
        con.execute("update runs set status='failed', steps_done=0, message=?, updated=? where run_id=?",
                    (message, now, run_id))
    con.commit()
    for run_id in run_ids:
        shutil.rmtree(root / "runs" / run_id / "checkpoints", ignore_errors=True)


def _prune(con: sqlite3.Connection, root: Path) -> tuple[dict[str, list[str]], dict[str, int]]:
    """Keep one checkpoint per run; -> unfinished groups holding one, and their steps done."""
    rows = con.execute("select run_id, status, coalesce(steps_done, 0) from runs").fetchall()
    done = {r for r, status, _ in rows if status == "completed"}
    groups: dict[str, list[str]] = {}
    steps: dict[str, int] = {}
    for run_id, status, s in rows:
        if status != "completed":
            g = group_of(run_id)
            groups.setdefault(g, []).append(run_id)
            steps[g] = max(steps.get(g, 0), int(s))
    for run in sorted((root / "runs").glob("*")):
        ckpts = (run / "checkpoints")
        if not ckpts.is_dir():
            continue
        for p in ckpts.iterdir():  # half-written checkpoints resume nothing
            if not (p / DESCRIPTION).is_file():
                shutil.rmtree(p, ignore_errors=True)
        if run.name in done:
            found = _complete(run)
            for it, p in found.items():
                if it != max(found):
                    shutil.rmtree(p)
            for state in run.glob("checkpoints/*/state"):
                shutil.rmtree(state)
    holding: dict[str, list[str]] = {}
    orphans: list[str] = []
    for g, run_ids in groups.items():
        found = {r: _complete(root / "runs" / r) for r in run_ids}
        if not any(found.values()):
            continue
        shared = set.intersection(*(set(f) for f in found.values()))
        if not shared:
            orphans += run_ids
            continue
        keep = max(shared)
        for f in found.values():
            for it, p in f.items():
                if it != keep:
                    shutil.rmtree(p)
        holding[g] = run_ids
    if orphans:
        _reset(con, root, orphans, RESTARTED)
        print(f"no iteration common to all seeds of {', '.join(sorted(orphans))}: they restart from 0")
    now = time.time()
    con.execute("update runs set status='failed', message=?, updated=? where status='running'", (INTERRUPTED, now))
    con.commit()
    return holding, steps


def _spare_policies(con: sqlite3.Connection, root: Path, results: Path, suite_file: Path) -> list[str]:
    """Completed runs whose policy neither the suite's remaining work nor a shipped reference
    needs, largest first. The median is taken over every completed run, with or without weights
    here, so that weights left behind by an earlier call do not move it; and a protagonist group
    whose median could still move (a seed not completed, or some seeds with a clean evaluation and
    some without) keeps every seed's policy, and so do the attackers trained on it."""
    from asabench.registry import Registry
    from asabench.suites import load_suite, runs_still_needed
    from ship_reference import clean_evaluation, median_seed_runs

    runs = {r: (status, kind, parent) for r, status, kind, parent in
            con.execute("select run_id, status, kind, parent from runs")}
    done = sorted(r for r, (status, _, _) in runs.items() if status == "completed")
    holding = [r for r in done if _complete(root / "runs" / r)]
    if not holding:
        return []
    need = runs_still_needed(load_suite(suite_file), Registry(results))
    groups: dict[str, list[str]] = {}
    for r, (_, kind, _) in runs.items():
        if kind != "attack":
            groups.setdefault(group_of(r), []).append(r)
    unsettled = {g for g, seeds in groups.items()
                 if any(runs[r][0] != "completed" for r in seeds)
                 or len({bool(clean_evaluation(con, r)) for r in seeds}) > 1}
    protected = {r for r, (_, kind, parent) in runs.items()
                 if group_of(parent if kind == "attack" and parent else r) in unsettled}
    spare = set(holding) - need - protected - median_seed_runs(con, done)
    return sorted(spare, key=lambda r: (-_size(root / "runs" / r), r))


def _drop_policies(con: sqlite3.Connection, root: Path, run_ids: list[str]) -> None:
    now = time.time()
    for run_id in run_ids:
        con.execute("update runs set message=?, updated=? where run_id=?", (NOT_CARRIED, now, run_id))
    con.commit()
    for run_id in run_ids:
        shutil.rmtree(root / "runs" / run_id / "checkpoints", ignore_errors=True)


def _pack(root: Path, out: Path, part_mb: int) -> int:
    for old in out.glob("registry.tar.gz.part*"):
        old.unlink()
    tar = subprocess.Popen(["tar", "-czf", "-", "-C", str(root), "registry.sqlite", "runs"], stdout=subprocess.PIPE)
    subprocess.run(["split", "-b", f"{part_mb}m", "-d", "-", str(out / "registry.tar.gz.part")], stdin=tar.stdout,
                   check=True)
    if tar.wait() != 0:
        raise SystemExit(f"error: tar of {root} failed")
    return sum(p.stat().st_size for p in out.glob("registry.tar.gz.part*"))


def pack(results: Path, out: Path, limit_mb: float = 20.0, part_mb: int = 15, suite: Path | None = None) -> int:
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="pack-", dir=out) as tmp:
        root = Path(tmp) / "registry"
        con = _copy(results, root)
        holding, steps = _prune(con, root)
        order = sorted(holding, key=lambda g: (steps[g], g))
        size = _pack(root, out, part_mb)
        if size > limit_mb * 1e6 and suite is not None:
            spare = _spare_policies(con, root, results, suite)
            while size > limit_mb * 1e6 and spare:
                # Largest first, and only as many as the excess (weights hardly compress): the
                # fewer left behind, the fewer a later edit of the suite could find missing.
                drop, freed = [], 0
                while spare and size - freed > limit_mb * 1e6:
                    drop.append(spare.pop(0))
                    freed += _size(root / "runs" / drop[-1] / "checkpoints")
                _drop_policies(con, root, drop)
                print(f"over {limit_mb:g} MB ({size / 1e6:.1f}): left behind the policies of {len(drop)} completed "
                      f"runs nothing left in the suite loads: {', '.join(drop)}")
                size = _pack(root, out, part_mb)
        while size > limit_mb * 1e6 and order:
            g = order.pop(0)
            _reset(con, root, sorted(holding[g]), RESTARTED)
            print(f"over {limit_mb:g} MB ({size / 1e6:.1f}): dropped the checkpoints and curves of "
                  f"{', '.join(sorted(holding[g]))} (at step {steps[g]:,}); they restart from 0")
            size = _pack(root, out, part_mb)
        con.close()
    print(f"packed {results} into {out}/registry.tar.gz.part* ({size / 1e6:.1f} MB)")
    if size > limit_mb * 1e6:
        print(f"error: {size / 1e6:.1f} MB with no unfinished run left to drop, over the {limit_mb:g} MB limit",
              file=sys.stderr)
        return 1
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--limit-mb", type=float, default=20.0)
    ap.add_argument("--part-mb", type=int, default=15)
    ap.add_argument("--suite", type=Path, default=None,
                    help="the suite being run: lets completed runs it no longer needs leave their policy behind")
    a = ap.parse_args(argv)
    if a.limit_mb <= 0 or a.part_mb < 1:
        print(f"error: --limit-mb must be positive and --part-mb at least 1 (got {a.limit_mb:g}, {a.part_mb})",
              file=sys.stderr)
        return 2
    if not (a.results / "registry.sqlite").is_file():
        print(f"error: no registry at {a.results / 'registry.sqlite'}", file=sys.stderr)
        return 2
    if a.suite is not None:
        from asabench.suites import load_suite

        try:
            load_suite(a.suite)
        except (OSError, ValueError) as e:  # SuiteError is a ValueError
            print(f"error: {e}", file=sys.stderr)
            return 2
    return pack(a.results, a.out, a.limit_mb, a.part_mb, a.suite)


if __name__ == "__main__":
    sys.exit(main())
