"""Build the whole report from one registry: figures, tables, statistics, index.md/index.html."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping

import pandas as pd

from asabench.registry import Registry, RegistryError
from asabench.report import aggregates as agg
from asabench.report import figures as figs
from asabench.report import robustness as rob
from asabench.report import stability as stab
from asabench.report import tables as tab
from asabench.report.common import (MISSING, PAPER_TASKS, CellIndex, budget_for, inferred_table_budget, max_return,
                                    order_tasks, resolve_table_budget)
from asabench.report.render import Doc, write_csv
from asabench.report.sources import (add_provenance, config_table, diverged_evaluations, diverged_warning, figure_stamp,
                                     mixed_configs, mixed_configs_warning, provenance, suite_label,
                                     uneven_cells_warning)
from asabench.report.style import relpath

PROTOCOL_TEXT = (
    "Every evaluation number follows the paper's protocol: for a cell (task, method, training budget, attack, "
    "evaluation budget, mass and damping scale) the evaluation rows are grouped by training seed, the "
    "median-performing seed is picked over the seeds' mean returns (`asabench.stats.median_seed`; with an even "
    "number of seeds the lower middle one), and that seed's mean ± std over its evaluation episodes is reported "
    "(population std; the paper uses 20 episodes). If a seed has several rows for one cell, deterministic-policy "
    "rows come first, then the 'mjx' backend, then the most episodes, then the strongest attacker (lowest mean). "
    "Rows of runs or attacker runs that are not 'completed' are left out, and so are rows made before their "
    "run or attacker last (re)started training (they scored earlier weights). '—' marks a cell without results; "
    "missing values are never shown as 0.")
FIG_TITLES = {
    "fig3": "Figure 3 — learning curves: PPO, NR-PPO, ATLA-PPO",
    "fig4": "Figure 4 — same-type attacks at other budgets",
    "fig5": "Figure 5 — cross-type attacks (robustness transfer)",
    "fig6": "Figure 6 — vulnerability of non-robust PPO",
    "fig7": "Figure 7 — learning curves: N-HYBRID-PPO, ASA-PPO",
    "fig8": "Figure 8 — model changes (mass and damping)",
}
STATS_TEXT = (
    "Beyond the paper (Agarwal et al. 2021, `asabench.stats`). Scores are per-seed mean returns of protagonists at "
    "the table budget; each attack kind is evaluated at its table budget (action-only η = tb, κ = 0; "
    "observation-only η = 0, κ = tb; hybrids η = κ = tb; co-trained at the run's own training budget). "
    "IQM = interquartile mean over seeds, with a 95% percentile stratified-bootstrap CI (2000 resamples). "
    "Across tasks, each task's returns are divided by its maximum (the episode length: DM Control rewards lie in "
    "[0, 1] per env step) and the bootstrap is stratified by task. "
    "With few seeds the IQM is close to the mean and CIs are wide.")
WORST_TEXT = (
    "Worst case: for each seed, the lowest mean return over every attack kind evaluated for it (clean excluded, "
    "the run's co-trained adversary included); the table gives the IQM [CI] of these per-seed worst cases and the "
    "attack kind whose IQM is lowest. Methods evaluated against more attack kinds face a harder minimum.")
POI_TEXT = (
    "Probability of improvement P(ASA-PPO > X): the chance that a random ASA-PPO seed beats a random seed of X "
    "(Mann-Whitney), with a 95% stratified-bootstrap CI. We use per-seed worst-case returns rather than one "
    "table's attack because the paper's claim is robustness to mixed attacks of unknown type; to keep the "
    "comparison fair the minimum is taken over the attack kinds evaluated for both methods on that task, "
    "excluding 'none' and 'co-trained' (each method's own adversary). Values above 0.5 favour ASA-PPO.")
STABILITY_TEXT = (
    "How each seed's training ended, from its clean deterministic evaluations during training (the tables' median "
    "seed hides the others). Final: the last evaluation's return; peak: the best one. Not learned: completed seeds "
    "whose peak stayed below half of the best peak any completed seed reached on the task, or below a tenth of the "
    "task's largest possible return. Dropped: seeds that learned but ended below half of their own peak. Paused, "
    "running and failed runs are listed with their state and left out of the IQM and those counts, since their "
    "last evaluation is not a final one. With fewer than four seeds the IQM is the mean.")


def _tasks(runs, curves, evals) -> list[str]:
    found = set()
    for df in (runs[runs["kind"] == "train"] if not runs.empty else runs, curves, evals):
        if not df.empty:
            found |= set(df["task"].dropna())
    return order_tasks(found)


def _title(suite_name) -> str:
    if not suite_name:
        return "asabench report"
    return f"asabench report — suite {suite_label(suite_name)}"


def add_stability(doc: Doc, table: pd.DataFrame, level: int = 3) -> None:
    doc.h(level, "Training stability", "stability")
    doc.p(STABILITY_TEXT)
    doc.table(table, "Per training cell, each seed's final (peak) return. File: "
              "[stats_stability.csv](stats_stability.csv).")


def add_stats(doc: Doc, iqms: pd.DataFrame, worst: pd.DataFrame, pois: pd.DataFrame, level: int = 2) -> None:
    doc.h(level, "Statistics beyond the paper", "statistics")
    doc.p(STATS_TEXT)
    if iqms.empty:
        doc.p(f"{MISSING} no evaluations of protagonists at the table budget.")
    for scope, table in agg.iqm_display(iqms).items():
        doc.table(table, f"IQM [95% CI] of per-seed mean returns — {scope} (column = attack kind).")
    doc.h(level + 1, "Worst case over attacks")
    doc.p(WORST_TEXT)
    doc.table(agg.worst_display(worst) if not worst.empty else pd.DataFrame({"result": [MISSING]}))
    doc.h(level + 1, "Probability of improvement of ASA-PPO")
    doc.p(POI_TEXT)
    doc.table(agg.poi_display(pois) if not pois.empty else pd.DataFrame({"result": [MISSING]}))


def build_report(results_root, out_dir, suite_name: str | None = None,
                 table_budget: Mapping[str, float] | None = None, registry_label: str | None = None,
                 suite_description: str | None = None, suite_progress: str | None = None) -> dict:
    """Read the registry at ``results_root`` once and write the report into ``out_dir``.

    ``suite_progress`` says how much of the suite the registry holds (suites.describe_progress), so
    that a reader knows whether the gaps are work not done or a registry of another suite.

    ``registry_label`` is the registry path the provenance names, when the report is built
    somewhere the registry will not stay (a reference is built in a scratch folder, then moved).

    Returns {"figures": [...], "tables": [...], "index": path of index.html, "index_md": ...,
    "missing": [...], "empty_figures": [...], "warnings": [...]} with absolute paths (warnings: what a
    reader must know first, e.g. cells pooling runs of different configs); ``out_dir/manifest.json`` holds
    the same with paths relative to ``out_dir`` plus a provenance summary.
    """
    root = Path(results_root).expanduser()
    if not root.is_dir():
        raise FileNotFoundError(f"results directory {root} does not exist (nothing to report)")
    out = Path(out_dir).expanduser().resolve()
    try:  # before the registry is read: an unwritable out_dir is the caller's to fix
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RegistryError(f"cannot create the report directory {Path(out_dir).expanduser()}: {e.strerror or e}; "
                            "pass --out a directory you can write") from None
    reg = Registry(root)
    runs, curves, evals = reg.runs_frame(), reg.curves_frame(), reg.evaluations_frame()
    segments = reg.segments_frame()
    tasks = _tasks(runs, curves, evals)
    inferred = inferred_table_budget(runs, tasks, table_budget)  # e.g. the quickstart's, without --suite
    tbud = {**resolve_table_budget(table_budget), **inferred}
    table_tasks = tasks or list(PAPER_TASKS)
    cells = CellIndex.from_frames(evals, runs, segments)

    # tables
    longs = {n: tab.table_long(cells, n, table_tasks, tbud) for n in tab.TABLES}
    table_files, missing = [], []
    for n, long in longs.items():
        table_files += tab.write_table(long, n, out)
        missing += tab.missing_cells(long)
    cells_csv = out / "cells.csv"
    summary = cells.summary_frame()
    write_csv(summary, cells_csv)
    config_csv = out / "configs.csv"
    write_csv(config_table(runs, segments), config_csv)
    diverged_csv = out / "diverged.csv"
    write_csv(diverged_evaluations(cells.rows), diverged_csv)

    # statistics
    tops = {t: max_return(runs, t) for t in tasks}
    iqms = agg.iqm_frame(cells, tasks, tbud, max_returns=tops)
    worst = agg.worst_frame(cells, tasks, tbud, iqms, max_returns=tops)
    pois = agg.poi_frame(cells, tasks, tbud, max_returns=tops)
    stats_doc = Doc(_title(suite_name) + ": statistics")
    add_stats(stats_doc, iqms, worst, pois)
    stability = stab.stability_frame(curves, runs)
    stability_table = stab.stability_display(stability)
    add_stability(stats_doc, stability_table)
    stats_md = out / "stats.md"
    stats_md.write_text(stats_doc.to_markdown(), encoding="utf-8")
    stat_files = [stats_md]
    for name, df in (("stats_iqm.csv", iqms), ("stats_worst.csv", worst), ("stats_poi.csv", pois),
                     ("stats_stability.csv", stability)):
        write_csv(df, out / name)
        stat_files.append(out / name)

    # the portfolio's worst case (beyond the paper; empty without `asabench robustness` verdicts)
    portfolio = rob.portfolio_frame(reg.robustness_frame(), runs)
    portfolio_csv = out / "robustness.csv"
    write_csv(portfolio, portfolio_csv)
    portfolio_md = out / "robustness.md"
    portfolio_doc = Doc(_title(suite_name) + ": worst case over the attack portfolio")
    add_portfolio(portfolio_doc, portfolio, [], out, level=2)
    portfolio_md.write_text(portfolio_doc.to_markdown(), encoding="utf-8")

    # figures
    prov = provenance(runs, curves, evals, cells.notes, registry_label or reg.db_path, segments, read=cells.rows)
    stamp = figure_stamp(prov, suite_name)
    ftasks = tasks or None
    fig_files = (figs.fig3_learning_curves(curves, out, ftasks, runs, stamp)
                 + figs.fig4_heatmaps(cells, out, ftasks, runs, stamp)
                 + figs.fig5_transfer(cells, out, ftasks, runs, stamp) + figs.fig6_vulnerability(cells, out, ftasks, runs, stamp)
                 + figs.fig7_hybrid_curves(curves, out, ftasks, runs, stamp)
                 + figs.fig8_model_change(cells, out, ftasks, runs, table_budget=tbud, stamp=stamp))
    empty = [f for f in fig_files if f.empty]
    missing += [f"figure {f.figure}{f' ({f.task})' if f.task else ''}: no data in registry; "
                f"{figs.NEEDS.get(f.figure, 'see its caption')}" for f in empty]
    diag_files = figs.diagnostics_figures(curves, out, ftasks, runs, stamp)  # beyond the paper: never "missing"
    portfolio_files = rob.fig_portfolio(portfolio, out, stamp)  # beyond the paper: only where there are verdicts

    warnings = _warnings(runs, cells.rows, summary)
    doc = _index(suite_name, prov, tasks, tbud, longs, fig_files + diag_files, out, iqms, worst, pois,
                 stability_table, missing, runs, evals, segments, suite_description, stamp, warnings, inferred,
                 suite_progress, portfolio, portfolio_files)
    index_md, index_html = out / "index.md", out / "index.html"
    index_md.write_text(doc.to_markdown(), encoding="utf-8")
    index_html.write_text(doc.to_html(), encoding="utf-8")

    all_tables = table_files + stat_files + [cells_csv, config_csv, diverged_csv, portfolio_csv, portfolio_md]
    manifest = {"figures": [str(f.path) for f in fig_files + diag_files + portfolio_files],
                "tables": [str(p) for p in all_tables],
                "index": str(index_html), "index_md": str(index_md), "missing": missing,
                "empty_figures": [str(f.path) for f in empty], "warnings": warnings}
    rel = {k: ([relpath(p, out) for p in v] if k in ("figures", "tables", "empty_figures")
               else relpath(v, out) if k in ("index", "index_md") else v) for k, v in manifest.items()}
    rel["provenance"] = prov
    rel["table_budget"] = {t: budget_for(t, tbud) for t in table_tasks}
    (out / "manifest.json").write_text(json.dumps(rel, indent=2, ensure_ascii=False), encoding="utf-8")
    return manifest


def add_portfolio(doc: Doc, portfolio: pd.DataFrame, figures: list, out: Path, level: int = 3) -> None:
    doc.h(level, "Worst case over the attack portfolio", "portfolio")
    doc.p(rob.TEXT)
    if portfolio.empty:
        doc.p(f"{MISSING} no portfolio verdicts in this registry (`asabench robustness --run ID --eta E --kappa K` "
              "stores them).", "note")
        return
    doc.table(rob.portfolio_display(portfolio), "Per protagonist cell, threat model, portfolio and budget. "
              "Files: [robustness.csv](robustness.csv), [robustness.md](robustness.md).")
    absent = portfolio[portfolio["absent_members"].astype(str) != ""]
    if not absent.empty:
        names = sorted({n for text in absent["absent_members"] for n in str(text).split(",") if n})
        doc.p(f"Members absent for some seed (recorded with the reason in each verdict's members): {', '.join(names)}.",
              "note")
    for f in figures:
        doc.figure(relpath(f.path, out), f.caption, f"portfolio {f.task or ''}".strip())


def _warnings(runs, read, summary) -> list[str]:
    """What a reader must know before trusting any number of the report (also printed by the CLI);
    `read`: the evaluation rows the report's cells are made of, `summary`: the cells (cells.csv)."""
    return [w for w in (mixed_configs_warning(mixed_configs(runs)), diverged_warning(diverged_evaluations(read)),
                        uneven_cells_warning(summary)) if w]


def _index(suite_name, prov, tasks, tbud, longs, fig_files, out, iqms, worst, pois, stability_table, missing,
           runs, evals, segments=None, suite_description=None, stamp="", warnings=(), inferred=(),
           suite_progress=None, portfolio=None, portfolio_files=()) -> Doc:
    doc = Doc(_title(suite_name))
    doc.p(f"Reproduction of Erdem & Üre (2025), \"Learning to Balance Mixed Adversarial Attacks for Robust RL\" "
          f"(ASA-PPO). Generated {prov['generated']} from {prov['runs']} runs and {prov['evaluations']} "
          f"evaluation rows. Tasks: {', '.join(tasks) if tasks else MISSING}.", "note")
    if suite_description:  # e.g. the smoke suite's "tiny, not a result", before anyone reads a number
        doc.p(f"Suite: {suite_description}.", "note")
    if suite_progress:
        doc.p(f"Of this suite, the registry holds: {suite_progress}.", "note")
    if stamp:
        doc.p(f"Where the numbers come from (the line under every figure): {stamp}.", "note")
    for warning in warnings:
        doc.p(warning, "warning")
    doc.items(["[How the numbers are computed](#protocol)", "[Headline](#headline)", "[Tables 2–5](#tables)",
               "[Worst case over the attack portfolio](#portfolio)", "[Figures 3–8](#figures)", "[Statistics](#statistics)", "[Missing results](#missing)",
               "[Provenance](#provenance)"])
    doc.h(2, "How the numbers are computed", "protocol")
    doc.p(PROTOCOL_TEXT)
    shown = tasks or list(PAPER_TASKS)
    doc.p("Table budget tb per task (protagonists: PPO (0, 0); NA, N-HYBRID, ASA (tb, tb); NR (tb, 0); "
          "ATLA (0, tb)): " + ", ".join(f"{t} {budget_for(t, tbud):g}" + (" (read off its runs; --suite sets it)"
                                                                         if t in inferred else "")
                                        for t in shown) + ".")

    doc.h(2, "Headline: our results against the paper's tables", "headline")
    doc.p("Per paper table and task: how many of the paper's cells have a result here, the median difference "
          "ours − paper over those cells, and the best method on each side (paper rows only).")
    doc.table(tab.headline(longs))

    doc.h(2, "Tables 2–5", "tables")
    for n, long in longs.items():
        wide, _ = tab.table_wide(long, n)
        doc.h(3, f"Table {n}")
        doc.table(wide, tab.TABLES[n].caption)
        doc.p(tab.table_notes(long, n) + f" Files: [md](table{n}.md), [LaTeX](table{n}.tex), [CSV](table{n}.csv).",
              "note")
    doc.p("Every median-seed cell in the registry: [cells.csv](cells.csv).", "note")
    add_portfolio(doc, portfolio if portfolio is not None else pd.DataFrame(), list(portfolio_files), out)

    doc.h(2, "Figures 3–8", "figures")
    for prefix, title in FIG_TITLES.items():
        doc.h(3, title)
        for f in [f for f in fig_files if f.figure == prefix]:
            doc.figure(relpath(f.path, out), f.caption, f"{prefix} {f.task or ''}".strip(), "empty" if f.empty else None)

    add_stats(doc, iqms, worst, pois)
    add_stability(doc, stability_table)
    doc.p("Also in [stats.md](stats.md), [stats_iqm.csv](stats_iqm.csv), [stats_worst.csv](stats_worst.csv), "
          "[stats_poi.csv](stats_poi.csv), [stats_stability.csv](stats_stability.csv).", "note")

    doc.h(3, "Training diagnostics")
    diag = [f for f in fig_files if f.figure == "diagnostics"]
    for f in diag:
        doc.figure(relpath(f.path, out), f.caption, f"diagnostics {f.task or ''}".strip())
    if not diag:
        doc.p("No PPO diagnostics (entropy, KL, losses) are stored for these runs: they were trained before the "
              "registry kept them.", "note")

    doc.h(2, "Missing results", "missing")
    if missing:
        doc.items(missing)
    else:
        doc.p("None: every paper cell and figure has data.")
    add_provenance(doc, prov, runs, evals, "configs.csv", segments)
    return doc
