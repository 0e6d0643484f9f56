"""What the persistent compilation cache saves: cold compiles (warm-up pass) against cache hits.

With `BENCH_WARM_JOBS` > 0, `tools/gpu_bench.sh` first runs every row of the benchmark as its own
process, several at a time, to fill JAX's persistent cache; the timed run that follows then loads
each program from the cache. (Off by default: on the H100 machine 12 parallel compiles were each
~4x slower, see benchmarks/README.md.) This module puts the two passes side by side: the warm-up's
compile time is the cold cost a fresh machine pays for that program (an upper bound, as other
compiles ran beside it), the timed run's is what a second command with the same shapes pays. The
warm-up's steps/s are not reported: its rows shared the GPU with each other.

    python -m asabench.bench_compile --warm out/warm/*.csv --main results/<date>-<card>.csv --out <md>
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

KEY = ["task", "row"]


def compile_table(warm_csvs: Sequence[str | Path], main_csv: str | Path):
    """One row per (task, row) measured in both passes. -> DataFrame.

    Columns: cold_compile_s / cold_cache (warm-up pass), cached_compile_s / cached_cache (timed
    run), saved_s = cold - cached, and speedup = cold / cached.
    """
    import pandas as pd

    warm = pd.concat([pd.read_csv(p) for p in warm_csvs], ignore_index=True)
    main = pd.read_csv(main_csv)
    for f in (warm, main):
        for col in ("error", "cache"):
            f[col] = f[col].astype("string").fillna("")
    warm = warm[warm["error"] == ""].drop_duplicates(KEY, keep="last")
    main = main[main["error"] == ""]
    merged = warm[KEY + ["compile_s", "cache"]].merge(main[KEY + ["compile_s", "cache"]], on=KEY,
                                                       suffixes=("_cold", "_cached"))
    out = pd.DataFrame({
        "task": merged["task"], "row": merged["row"],
        "cold_compile_s": merged["compile_s_cold"], "cold_cache": merged["cache_cold"],
        "cached_compile_s": merged["compile_s_cached"], "cached_cache": merged["cache_cached"],
    })
    out["saved_s"] = out["cold_compile_s"] - out["cached_compile_s"]
    out["speedup"] = out["cold_compile_s"] / out["cached_compile_s"].where(out["cached_compile_s"] > 0)
    order = {t: i for i, t in enumerate(dict.fromkeys(main["task"]))}
    rows = {r: i for i, r in enumerate(main["row"])}
    out["_k"] = [(order.get(t, 99), rows.get(r, 99)) for t, r in zip(out["task"], out["row"])]
    return out.sort_values("_k").drop(columns="_k").reset_index(drop=True)


def _fmt(v) -> str:
    if isinstance(v, float):
        return "" if v != v else f"{v:,.1f}"
    return str(v)


def write_compile_report(warm_csvs: Sequence[str | Path], main_csv: str | Path, out_md: str | Path,
                         jobs: int | None = None) -> Path:
    """Write the Markdown table (and a CSV beside it). -> the Markdown path."""
    df = compile_table(warm_csvs, main_csv)
    out_md = Path(out_md)
    cols = list(df.columns)
    lines = [
        f"# Compilation: cold against the persistent cache ({Path(main_csv).stem})",
        "",
        f"- timed run: `{main_csv}`",
        f"- warm-up pass: {len(warm_csvs)} process(es), one row each"
        + (f", {jobs} at a time" if jobs else "") + "; each filled the shared cache directory.",
        "- cold_compile_s: the warm-up row's compile time (first call minus a steady one) with an empty "
        "cache, measured while other warm-up compiles ran beside it (an upper bound for one compile alone).",
        "- cached_compile_s: the same program's compile time in the timed run, loading from the cache.",
        "",
        "| " + " | ".join(cols) + " |",
        "|" + "---|" * len(cols),
        *("| " + " | ".join(_fmt(v) for v in r) + " |" for r in df.itertuples(index=False)),
        "",
    ]
    if len(df):
        lines.append(f"Total over {len(df)} rows: cold {df['cold_compile_s'].sum():,.0f}s, cached "
                     f"{df['cached_compile_s'].sum():,.0f}s, saved {df['saved_s'].sum():,.0f}s.")
    out_md.parent.mkdir(parents=True, exist_ok=True)
    out_md.write_text("\n".join(lines) + "\n")
    df.to_csv(out_md.with_suffix(".csv"), index=False)
    return out_md


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m asabench.bench_compile", description=__doc__.split("\n")[0])
    p.add_argument("--warm", nargs="+", required=True, help="the warm-up pass's CSV files")
    p.add_argument("--main", required=True, help="the timed run's CSV file")
    p.add_argument("--out", required=True, help="the Markdown file to write (a CSV goes beside it)")
    p.add_argument("--jobs", type=int, default=None, help="how many warm-up processes ran at a time")
    a = p.parse_args(argv)
    from asabench.profiling import print_written

    return print_written(lambda: write_compile_report(a.warm, a.main, a.out, a.jobs))


if __name__ == "__main__":
    raise SystemExit(main())
