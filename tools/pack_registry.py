"""Pack a registry for carrying to the next GPU call: registry.tar.gz.part* of at most LIMIT MB in all.

    python tools/pack_registry.py RESULTS OUTDIR [--limit-mb 36] [--part-mb 15]

Keeps the latest checkpoint of every run, and training state only for runs not completed (a
completed run needs its policy alone). A device call carries at most 64 MiB, and the wheelhouse
takes 26 of it, so when the packed registry is over the limit the least-advanced unfinished
run groups lose their checkpoints and curves: they are marked in the registry as restarting from step 0, so the
next sweep trains them again from scratch rather than resuming a state it cannot find. Completed
runs, curves and evaluations are never dropped; if they alone exceed the limit, this fails.
"""

from __future__ import annotations

import argparse
import re
import shutil
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

RESTARTED = "checkpoint dropped to fit the device carry; the next sweep trains it from step 0"


def _prune(root: Path, done: set[str]) -> None:
    for run in sorted((root / "runs").glob("*")):
        ckpts = sorted(p for p in (run / "checkpoints").glob("*") if (p / "description.json").is_file())
        for old in ckpts[:-1]:
            shutil.rmtree(old)
        if run.name in done:
            for state in run.glob("checkpoints/*/state"):
                shutil.rmtree(state)


def _pack(root: Path, out: Path, part_mb: int) -> int:
    for old in out.glob("registry.tar.gz.part*"):
        old.unlink()
    tar = subprocess.Popen(["tar", "-czf", "-", "-C", str(root), "registry.sqlite", "runs"], stdout=subprocess.PIPE)
    subprocess.run(["split", "-b", f"{part_mb}m", "-d", "-", str(out / "registry.tar.gz.part")], stdin=tar.stdout,
                   check=True)
    if tar.wait() != 0:
        raise SystemExit(f"error: tar of {root} failed")
    return sum(p.stat().st_size for p in out.glob("registry.tar.gz.part*"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--limit-mb", type=float, default=36.0)
    ap.add_argument("--part-mb", type=int, default=15)
    a = ap.parse_args(argv)
    db = a.results / "registry.sqlite"
    if not db.is_file():
        print(f"error: no registry at {db}", file=sys.stderr)
        return 2
    a.out.mkdir(parents=True, exist_ok=True)
    con = sqlite3.connect(db)
    done = {r[0] for r in con.execute("select run_id from runs where status='completed'")}
    con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    _prune(a.results, done)
    # Unfinished run groups (the seeds of one cell restart together) holding a checkpoint, least
    # advanced first: the cheapest to train again.
    groups: dict[str, list[str]] = {}
    progress: dict[str, int] = {}
    for run_id, steps in con.execute("select run_id, coalesce(steps_done, 0) from runs where status != 'completed'"):
        if (a.results / "runs" / run_id / "checkpoints").is_dir():
            g = re.sub(r"-s\d+$", "", run_id)
            groups.setdefault(g, []).append(run_id)
            progress[g] = max(progress.get(g, 0), int(steps))
    order = sorted(groups, key=lambda g: (progress[g], g))
    size = _pack(a.results, a.out, a.part_mb)
    while size > a.limit_mb * 1e6 and order:
        g = order.pop(0)
        for run_id in sorted(groups[g]):
            shutil.rmtree(a.results / "runs" / run_id / "checkpoints")
            # Its curves go too: a retrained run must not show points of the one dropped.
            con.execute("delete from curves where run_id=?", (run_id,))
            con.execute("update runs set steps_done=0, message=?, updated=? where run_id=?", (RESTARTED, time.time(), run_id))
        con.commit()
        con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        print(f"over {a.limit_mb:g} MB ({size / 1e6:.1f}): dropped the checkpoints and curves of {', '.join(sorted(groups[g]))} "
              f"(at step {progress[g]:,}); they restart from 0")
        size = _pack(a.results, a.out, a.part_mb)
    con.close()
    print(f"packed {a.results} into {a.out}/registry.tar.gz.part* ({size / 1e6:.1f} MB)")
    if size > a.limit_mb * 1e6:
        print(f"error: completed runs alone take {size / 1e6:.1f} MB, over the {a.limit_mb:g} MB limit", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
