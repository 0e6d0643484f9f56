"""The paper's Tables 2-5 from the registry, beside the published values (pure pandas).

Every number follows the paper's protocol (see :mod:`asabench.report.common`): the
median-performing seed's mean ± std over its evaluation episodes.  Protagonists are taken "at the
table budget" tb of each task (ppo (0, 0); na, nhybrid, asa (tb, tb); nr (tb, 0); atla (0, tb)),
and attacked at the table budget of the attack kind (action-only (tb, 0), observation-only
(0, tb), hybrids (tb, tb)).  Rows the paper does not have are marked "†" (beyond the paper).
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Mapping

import numpy as np
import pandas as pd

from asabench.report.common import (MISSING, CellIndex, attack_budget, budget_for, fmt_budget, fmt_ms, label,
                                    train_budget)
from asabench.report.render import latex_table, md_table, write_csv

# Our attack kind -> the attack label of published_tables.csv
PAPER_ATTACK = {"none": "none", "naive-hybrid": "naive-hybrid", "hybrid": "asa-hybrid",
                "action": "action", "obs": "observation"}
ATTACK_TITLE = {"none": "no attack", "naive-hybrid": "naive hybrid", "hybrid": "ASA-HYBRID",
                "action": "action", "obs": "observation"}
BEYOND = "†"


@dataclass(frozen=True)
class TableSpec:
    number: int
    caption: str
    methods: tuple[str, ...]
    extra: tuple[str, ...]
    attacks: tuple[str, ...]


TABLES: dict[int, TableSpec] = {t.number: t for t in (
    TableSpec(2, "Table 2. Test performance on the vanilla environment (no adversary, no perturbation).",
              ("ppo", "na", "nr", "atla", "nhybrid", "asa"), (), ("none",)),
    TableSpec(3, "Table 3. Test performance against a learned naive hybrid attacker (N-HYBRID architecture, "
                 "trained afresh against each protagonist).",
              ("na", "nr", "atla", "nhybrid"), ("ppo", "asa"), ("naive-hybrid",)),
    TableSpec(4, "Table 4. Test performance against a learned ASA-HYBRID attacker (balanced two-head, "
                 "trained afresh against each protagonist).",
              ("na", "nr", "atla", "asa"), ("ppo", "nhybrid"), ("hybrid",)),
    TableSpec(5, "Table 5. Protagonists trained against hybrid attackers, tested against an action-only "
                 "(η = tb, κ = 0) or observation-only (η = 0, κ = tb) learned attacker.",
              ("nhybrid", "asa"), (), ("action", "obs")),
)}

LONG_COLUMNS = ["table", "task", "method", "label", "beyond_paper", "attack", "train_eta", "train_kappa",
                "eval_eta", "eval_kappa", "n_seeds", "n_trained", "median_seed", "episodes", "mean", "std", "ours",
                "paper_mean", "paper_std", "paper", "delta"]


def published_tables() -> pd.DataFrame:
    """asabench/data/published_tables.csv (table, env, method, attack, mean, std)."""
    try:
        with resources.files("asabench").joinpath("data/published_tables.csv").open("r") as fh:
            return pd.read_csv(fh)
    except (FileNotFoundError, ModuleNotFoundError):
        return pd.read_csv(Path(__file__).resolve().parents[1] / "data" / "published_tables.csv")


def _paper_lookup(published: pd.DataFrame) -> dict[tuple, tuple[float, float]]:
    return {(int(r.table), r.env, r.method, r.attack): (float(r.mean), float(r.std))
            for r in published.itertuples(index=False)}


def table_long(cells: CellIndex, number: int, tasks: list[str], table_budget: Mapping[str, float],
               published: pd.DataFrame | None = None) -> pd.DataFrame:
    """One row per (task, method, attack) of table ``number``: our median-seed value and the paper's."""
    spec = TABLES[number]
    paper = _paper_lookup(published if published is not None else published_tables())
    rows = []
    for method in spec.methods + spec.extra:
        for task in tasks:
            tb = budget_for(task, table_budget)
            train = train_budget(method, tb)
            for attack in spec.attacks:
                ev = attack_budget(attack, tb, train)
                got = cells.get(task, method, train, attack, ev)
                pm, ps = paper.get((number, task, label(method), PAPER_ATTACK[attack]), (np.nan, np.nan))
                mean = got["mean"] if got else np.nan
                rows.append({
                    "table": number, "task": task, "method": method, "label": label(method),
                    "beyond_paper": method in spec.extra, "attack": attack,
                    "train_eta": train[0], "train_kappa": train[1], "eval_eta": ev[0], "eval_kappa": ev[1],
                    "n_seeds": got["n_seeds"] if got else 0,
                    "n_trained": got["n_trained"] if got else cells.trained_count(task, method, train),
                    "median_seed": got["seed"] if got else None,
                    "episodes": got["episodes"] if got else None, "mean": mean,
                    "std": got["std"] if got else np.nan, "ours": fmt_ms(mean, got["std"] if got else None),
                    "paper_mean": pm, "paper_std": ps, "paper": fmt_ms(pm, ps),
                    "delta": mean - pm if got and np.isfinite(pm) else np.nan,
                })
    df = pd.DataFrame(rows, columns=LONG_COLUMNS)
    for col in ("median_seed", "episodes"):
        df[col] = df[col].astype("Int64")
    return df


def _group_title(task: str, attack: str, spec: TableSpec) -> str:
    return f"{task} · {ATTACK_TITLE[attack]}" if len(spec.attacks) > 1 else task


def table_wide(long: pd.DataFrame, number: int) -> tuple[pd.DataFrame, list[tuple[str, int]]]:
    """The display form: a row per method, per task (and attack) an "ours (n)" and a "paper" column.

    Returns (frame, header groups for LaTeX).
    """
    spec = TABLES[number]
    tasks = list(dict.fromkeys(long["task"]))
    out, groups = [], [("", 1)]
    for task in tasks:
        for attack in spec.attacks:
            groups.append((_group_title(task, attack, spec), 2))
    for method in spec.methods + spec.extra:
        name = label(method) + (BEYOND if method in spec.extra else "")
        row = {"Method": name}
        for task in tasks:
            for attack in spec.attacks:
                sel = long[(long["method"] == method) & (long["task"] == task) & (long["attack"] == attack)]
                g = _group_title(task, attack, spec)
                if sel.empty:
                    row[f"{g}: ours"], row[f"{g}: paper"] = MISSING, MISSING
                    continue
                r = sel.iloc[0]
                n = seed_count(r["n_seeds"], r["n_trained"])
                ours = r["ours"] if r["ours"] == MISSING else f"{r['ours']} ({n})"
                row[f"{g}: ours"], row[f"{g}: paper"] = ours, r["paper"]
        out.append(row)
    return pd.DataFrame(out), groups


def seed_count(n_seeds, n_trained) -> str:
    """"n=5", or "n=4 of 5" when fewer seeds were evaluated than trained."""
    n, k = int(n_seeds), int(n_trained)
    return f"n={n}" if k <= n else f"n={n} of {k}"


def table_notes(long: pd.DataFrame, number: int) -> str:
    spec = TABLES[number]
    tbs = long.groupby("task", sort=False)[["train_eta", "train_kappa", "eval_eta", "eval_kappa"]].max()
    budgets = "; ".join(f"{t}: tb = {b:g}" for t, b in tbs.max(axis=1).items())
    short = bool((long["n_trained"] > long["n_seeds"]).any())
    text = ("Ours: mean ± std over the evaluation episodes of the median-performing seed (n = number of "
            "seeds evaluated in the cell" + ("; \"n=k of K\": K seeds were trained, K − k of them have no "
                                             "evaluation here" if short else "")
            + "); paper: Erdem & Üre (2025). '—' means no result.")
    if spec.extra:
        text += f" {BEYOND} not in the paper's table (beyond-paper row; no published value)."
    if budgets:
        text += f" Budgets: {budgets}."
    return text


def write_table(long: pd.DataFrame, number: int, out_dir: Path) -> list[Path]:
    """table{n}.md, table{n}.tex and table{n}.csv (the long form, numbers and formatted text)."""
    spec = TABLES[number]
    wide, groups = table_wide(long, number)
    notes = table_notes(long, number)
    out_dir = Path(out_dir)
    md = out_dir / f"table{number}.md"
    md.write_text(f"**{spec.caption}**\n\n{md_table(wide)}\n\n{notes}\n", encoding="utf-8")
    tex_cols = wide.copy()
    tex_cols.columns = ["Method"] + [c.split(": ")[-1] for c in wide.columns[1:]]
    tex = out_dir / f"table{number}.tex"
    tex.write_text(latex_table(tex_cols, f"{spec.caption} {notes}", f"tab:asabench-table{number}", groups),
                   encoding="utf-8")
    csv = out_dir / f"table{number}.csv"
    write_csv(long, csv)
    return [md, tex, csv]


def missing_cells(long: pd.DataFrame) -> list[str]:
    out = []
    for r in long.itertuples(index=False):
        if not np.isfinite(r.mean):
            where = "no attack" if r.attack == "none" else f"{r.attack} at {fmt_budget(r.eval_eta, r.eval_kappa)}"
            trained = f" of its {int(r.n_trained)} trained seed(s)" if r.n_trained else ""
            out.append(f"table {r.table}: {r.label} / {r.task} ({where}, trained at "
                       f"{fmt_budget(r.train_eta, r.train_kappa)}): no evaluation{trained}")
    return out


def headline(longs: Mapping[int, pd.DataFrame]) -> pd.DataFrame:
    """Per paper table and task: cells reproduced, median difference to the paper, best method each side."""
    rows = []
    for number, long in longs.items():
        spec = TABLES[number]
        for task, sub in long.groupby("task", sort=False):
            for attack in spec.attacks:
                s = sub[(sub["attack"] == attack) & ~sub["beyond_paper"]]
                have = s[np.isfinite(s["mean"])]
                paper = s[np.isfinite(s["paper_mean"])]
                best_ours = have.loc[have["mean"].idxmax(), "label"] if len(have) else MISSING
                best_paper = paper.loc[paper["paper_mean"].idxmax(), "label"] if len(paper) else MISSING
                d = have["delta"].dropna()
                rows.append({"Table": number, "Task": task, "Attack": ATTACK_TITLE[attack],
                             "cells with a result": f"{len(have)}/{len(s)}",
                             "median Δ vs paper": f"{d.median():+.1f}" if len(d) else MISSING,
                             "best method (ours)": best_ours, "best method (paper)": best_paper})
    return pd.DataFrame(rows)
