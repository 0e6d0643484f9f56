"""Copy a finished suite's registry into results/reference/<name>/ and regenerate its report there.

    python tools/ship_reference.py RESULTS DEST --suite suites/quick.toml [--max-mb 30]

What is shipped: the whole registry database (every run, curve and evaluation: the report needs
nothing else) and the policy of the latest checkpoint of each completed run, so that anyone can
evaluate the shipped agents again. Training state and the checkpoints of unfinished runs are
left behind. If the policies exceed --max-mb, only each group's median seed (by its last clean
evaluation, the seed the paper reports) keeps its policy. The suite file goes in as
DEST/suite.toml, so the folder regenerates with the suite it was run with. DEST is replaced.
"""

from __future__ import annotations

import argparse
import re
import shutil
import sqlite3
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _median_seeds(con: sqlite3.Connection, run_ids: list[str]) -> set[str]:
    from asabench.stats import median_seed

    groups: dict[str, dict[int, str]] = {}
    for run_id in run_ids:
        m = re.fullmatch(r"(.*)-s(\d+)", run_id)
        group, seed = (m.group(1), int(m.group(2))) if m else (run_id, 0)
        groups.setdefault(group, {})[seed] = run_id
    keep = set()
    for by_seed in groups.values():
        last = {}
        for seed, run_id in by_seed.items():
            row = con.execute("select value from curves where run_id=? and kind='eval' order by step desc limit 1",
                              (run_id,)).fetchone()
            last[seed] = np.array([row[0] if row else np.nan])
        ok = {s: v for s, v in last.items() if np.isfinite(v).all()}
        keep.add(by_seed[median_seed(ok)] if ok else by_seed[min(by_seed)])
    return keep


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path)
    ap.add_argument("dest", type=Path)
    ap.add_argument("--suite", type=Path, required=True)
    ap.add_argument("--max-mb", type=float, default=30.0)
    a = ap.parse_args(argv)
    src_db = a.results / "registry.sqlite"
    if not src_db.is_file():
        print(f"error: no registry at {src_db}", file=sys.stderr)
        return 2
    if not a.suite.is_file():
        print(f"error: no suite file {a.suite}", file=sys.stderr)
        return 2
    from asabench.report.build import build_report
    from asabench.suites import load_suite

    suite = load_suite(a.suite)
    tmp = a.dest.with_name(a.dest.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "runs").mkdir(parents=True)
    # sqlite's backup API gives a consistent copy even with the WAL of a live registry.
    src, dst = sqlite3.connect(src_db), sqlite3.connect(tmp / "registry.sqlite")
    src.backup(dst)
    src.close()
    done = [r[0] for r in dst.execute("select run_id from runs where status='completed' order by run_id")]
    policies = {}
    for run_id in done:
        ckpts = sorted(p for p in (a.results / "runs" / run_id / "checkpoints").glob("*")
                       if (p / "description.json").is_file())
        if ckpts:
            policies[run_id] = ckpts[-1]
    total = sum(_size(p / "policy") for p in policies.values())
    keep = set(policies)
    if total > a.max_mb * 1e6:
        keep = _median_seeds(dst, list(policies))
        print(f"policies take {total / 1e6:.1f} MB, over {a.max_mb:g}: shipping the median seed of each group only")
    dst.close()
    for run_id in sorted(keep):
        ck = policies[run_id]
        out = tmp / "runs" / run_id / "checkpoints" / ck.name
        shutil.copytree(ck / "policy", out / "policy")
        shutil.copy2(ck / "description.json", out / "description.json")
    shutil.copy2(a.suite, tmp / "suite.toml")
    size = _size(tmp)
    if size > a.max_mb * 1e6:
        shutil.rmtree(tmp)
        print(f"error: {size / 1e6:.1f} MB even with median seeds only, over --max-mb {a.max_mb:g}", file=sys.stderr)
        return 1
    build_report(tmp, tmp / "report", suite.name, suite.table_budget)
    shutil.rmtree(a.dest, ignore_errors=True)
    tmp.rename(a.dest)
    print(f"shipped {len(done)} completed runs ({len(keep)} with their policy), {_size(a.dest) / 1e6:.1f} MB "
          f"with the report, into {a.dest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
