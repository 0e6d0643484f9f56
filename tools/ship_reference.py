"""Copy a finished suite's registry into results/reference/<name>/ and regenerate its report there.

    python tools/ship_reference.py RESULTS DEST --suite suites/quick.toml [--max-mb 30]

What is shipped: the whole registry database (every run, curve and evaluation: the report needs
nothing else), its report, the suite file as DEST/suite.toml (so the folder regenerates with
the suite it was run with), the logs/ folder of the reference it replaces (if they share runs),
and the policy of the latest checkpoint of each completed run, so that anyone can evaluate the
shipped agents again. Training state and the checkpoints of unfinished runs stay behind. If everything exceeds --max-mb, only the median seed of each
protagonist group keeps its policy (median of the clean evaluation, the seed Table 2 reports;
other cells may report another seed, whose numbers are in the database all the same), together
with the attackers trained against it. DEST, if it exists, must be a shipped reference; it is
replaced only once the new one is complete.
"""

from __future__ import annotations

import argparse
import shutil
import sqlite3
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def clean_evaluation(con: sqlite3.Connection, run_id: str) -> list[tuple[float]]:
    """The clean cell's mean as the report reads it (nominal dynamics, MJX, deterministic first), or []."""
    return con.execute("select mean from evaluations where run_id=? and attack='none' and mean is not null "
                       "and coalesce(eta, 0)=0 and coalesce(kappa, 0)=0 and coalesce(mass_scale, 1)=1 "
                       "and coalesce(damping_scale, 1)=1 and coalesce(backend, 'mjx')='mjx' "
                       "order by deterministic desc, episodes desc limit 1", (run_id,)).fetchall()


def median_seed_runs(con: sqlite3.Connection, run_ids: list[str]) -> set[str]:
    """Per protagonist group the median seed by clean return; attackers follow their victim."""
    from asabench.registry import group_of
    from asabench.stats import median_seed

    rows = {r[0]: r[1:] for r in con.execute("select run_id, kind, seed, parent from runs")}
    groups: dict[str, dict[int, str]] = {}
    for run_id in run_ids:
        if rows[run_id][0] != "attack":
            groups.setdefault(group_of(run_id), {})[int(rows[run_id][1])] = run_id
    keep = set()
    for by_seed in groups.values():
        clean = {}
        for seed, run_id in by_seed.items():
            got = clean_evaluation(con, run_id)
            if not got:  # no clean evaluation: the last point of the training-time evaluation curve
                got = con.execute("select value from curves where run_id=? and kind='eval' and value is not null "
                                  "order by step desc limit 1", (run_id,)).fetchall()
            clean[seed] = np.array([g[0] for g in got], dtype=float)
        ok = {s: v for s, v in clean.items() if np.isfinite(v).any()}
        keep.add(by_seed[median_seed(ok)] if ok else by_seed[min(by_seed)])
    keep |= {r for r in run_ids if rows[r][0] == "attack" and rows[r][2] in keep}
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

    if a.max_mb <= 0:
        print(f"error: --max-mb must be positive (got {a.max_mb:g})", file=sys.stderr)
        return 2
    try:
        suite = load_suite(a.suite)
    except ValueError as e:  # SuiteError: a one-line message naming the file and what is wrong
        print(f"error: {e}", file=sys.stderr)
        return 2
    dest = a.dest
    if dest.exists() and not ((dest / "registry.sqlite").is_file() and (dest / "suite.toml").is_file()):
        print(f"error: {dest} exists and is not a shipped reference (no registry.sqlite and suite.toml); "
              "name a new folder", file=sys.stderr)
        return 2
    tmp = dest.with_name(dest.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        return _ship(a.results, tmp, dest, a.suite, suite, a.max_mb, build_report)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _ship(results: Path, tmp: Path, dest: Path, suite_file: Path, suite, max_mb: float, build_report) -> int:
    from asabench import checkpoint

    (tmp / "runs").mkdir(parents=True)
    if (dest / "logs").is_dir():  # the runs' logs cannot be rebuilt from the registry: keep them,
        with sqlite3.connect(dest / "registry.sqlite") as old_db, sqlite3.connect(results / "registry.sqlite") as new_db:
            shared = ({r[0] for r in old_db.execute("select run_id from runs")}
                      & {r[0] for r in new_db.execute("select run_id from runs")})
        if shared:  # if they describe runs of the new registry
            shutil.copytree(dest / "logs", tmp / "logs")
        else:
            print(f"note: {dest / 'logs'} describes none of the new registry's runs; not kept")
    # sqlite's backup API gives a consistent copy even beside a live registry's WAL. The copy stays
    # in WAL mode, as `Registry` sets it: opening the shipped file then changes none of its bytes.
    dst = sqlite3.connect(tmp / "registry.sqlite")
    with sqlite3.connect(results / "registry.sqlite") as src:
        src.backup(dst)
    shutil.copy2(suite_file, tmp / "suite.toml")
    build_report(tmp, tmp / "report", suite.name, suite.table_budget, registry_label=str(dest / "registry.sqlite"),
                 suite_description=suite.description)
    done = [r[0] for r in dst.execute("select run_id from runs where status='completed' order by run_id")]
    policies = {}
    for run_id in done:
        ck = checkpoint.latest(results / "runs" / run_id)
        if ck is not None:
            policies[run_id] = ck
    room = max_mb * 1e6 - _size(tmp)  # what the database, the report and the suite leave
    total = sum(_size(p / "policy") for p in policies.values())
    keep = set(policies)
    if total > room:
        # the median over every completed run, not only those whose weights are here
        keep = median_seed_runs(dst, done) & set(policies)
        print(f"policies take {total / 1e6:.1f} MB, {room / 1e6:.1f} MB left beside the database and report: "
              "shipping the median seed of each group only")
    dst.close()
    for run_id in sorted(keep):
        ck = policies[run_id]
        out = tmp / "runs" / run_id / "checkpoints" / ck.name
        shutil.copytree(ck / "policy", out / "policy")
        shutil.copy2(ck / "description.json", out / "description.json")
    size = _size(tmp)
    if size > max_mb * 1e6:
        print(f"error: {size / 1e6:.1f} MB with median seeds only, over --max-mb {max_mb:g}", file=sys.stderr)
        return 1
    old = dest.with_name(dest.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if dest.exists():
        dest.rename(old)
    tmp.rename(dest)
    shutil.rmtree(old, ignore_errors=True)
    print(f"shipped {len(done)} completed runs ({len(keep)} with their policy), {size / 1e6:.1f} MB "
          f"with the report, into {dest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
