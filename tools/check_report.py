"""Check that a report directory holds every figure and table of the paper: `check_report.py DIR`."""

import json
import sys
from pathlib import Path

FIGURES = [f"fig{n}" for n in range(3, 9)]
TABLES = [f"table{n}.{ext}" for n in range(2, 6) for ext in ("md", "tex", "csv")]
STATS = ["stats_iqm.csv", "stats_worst.csv", "stats_poi.csv", "stats_stability.csv"]


def main(out: str) -> int:
    root = Path(out)
    manifest = json.loads((root / "manifest.json").read_text())
    problems = []
    for name in ["index.md", "index.html", "stats.md", *TABLES, *STATS]:
        if not (root / name).is_file() or (root / name).stat().st_size == 0:
            problems.append(f"missing or empty: {name}")
    pngs = {p.name for p in root.glob("*.png")}
    for fig in FIGURES:
        if not any(name.startswith(fig) for name in pngs):
            problems.append(f"no {fig}*.png")
    empty = manifest.get("empty_figures", [])
    for path in manifest.get("figures", []):
        if not (root / path).is_file():
            problems.append(f"manifest names a missing figure: {path}")
    print(f"report {root}: {len(pngs)} figures, {len(TABLES) + len(STATS)} table files checked, "
          f"{len(empty)} empty figure(s)")
    for e in empty:
        print(f"  empty figure: {e}")
    if problems:
        print("\n".join(problems))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "results/smoke/report"))
