"""``python -m asabench.report --results DIR --out DIR [--suite NAME] [--budget TASK=TB ...]``."""

from __future__ import annotations

import argparse
import json
import sys


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m asabench.report", description=__doc__)
    ap.add_argument("--results", required=True, help="results directory (holds registry.sqlite)")
    ap.add_argument("--out", required=True, help="report directory to write")
    ap.add_argument("--suite", default=None, help="suite name shown in the title")
    ap.add_argument("--budget", action="append", default=[], metavar="TASK=TB",
                    help="table budget of a task (eta = kappa), e.g. CheetahRun=0.1; repeatable")
    args = ap.parse_args(argv)
    budgets = {}
    for item in args.budget:
        task, sep, value = item.partition("=")
        if not sep:
            ap.error(f"--budget expects TASK=VALUE, got {item!r}")
        budgets[task] = float(value)
    from asabench.report.build import build_report

    try:
        manifest = build_report(args.results, args.out, args.suite, budgets or None)
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for warning in manifest["warnings"]:
        print(warning, file=sys.stderr)
    print(json.dumps({"index": manifest["index"], "figures": len(manifest["figures"]),
                      "tables": len(manifest["tables"]), "missing": len(manifest["missing"]),
                      "warnings": len(manifest["warnings"])}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
