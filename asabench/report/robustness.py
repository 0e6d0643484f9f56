"""Worst case over the attack portfolio (beyond the paper): its table and figure.

Read from the registry's `robustness` table (`asabench robustness`, :mod:`asabench.portfolio`), in
the rliable manner: `portfolio_frame` computes every number (pure pandas/numpy), `portfolio_display`
formats the table and `fig_portfolio` only draws. Tables 2-5 keep the paper's protocol; this
table answers "how low can an attack of this budget push each seed".

A *cell* is (task, method, training budget, threat model, portfolio hash, episodes, budget (η, κ)).
Per cell, over the protagonist's seeds (one verdict each):

* worst case: each seed's lowest member mean (its verdict), aggregated by IQM (`stats.iqm`; with
  fewer than 4 seeds it is the mean) and by the median;
* most often worst: the member that was the seed's worst most often (ties: the lower IQM);
* strongest single attack: the one member whose IQM over the seeds of its per-seed means is
  lowest. It is at or above the worst case: the per-seed minimum can pick a different member
  for each seed;
* CVaR10: per seed, the lowest over members of the mean of that member's worst 10% of episodes
  (episodes pooled per seed and member, `portfolio.cvar`), then aggregated over seeds by IQM;
* AUC: the area under the IQM worst case against the budget, by the trapezoid rule over the
  budgets stored for the (task, method, training budget, threat, portfolio, κ/η ratio), divided
  by the budget range: the mean worst-case return over that range, in return units. With fewer
  than two budgets it is missing.

Verdicts of runs that are not completed are left out. Rows of different portfolio hashes (another
version, scale or member setting) are never pooled: each is its own row.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pandas as pd

from asabench.report.common import DECIMALS, MISSING, fmt_budget, label, order_methods, order_tasks, unfinished_runs
from asabench.stats import iqm

CELL = ("task", "method", "train_eta", "train_kappa", "threat", "portfolio", "version", "scale", "episodes", "eta",
        "kappa")
COLUMNS = list(CELL) + ["ratio", "n_seeds", "worst_iqm", "worst_median", "worst_min", "worst_max", "most_often_worst",
                        "most_often_count", "strongest_attack", "strongest_iqm", "cvar10_iqm", "absent_members",
                        "auc", "auc_budgets"]
TEXT = (
    "Beyond the paper (issue 42): every seed attacked by the whole attack portfolio of `asabench robustness` at "
    "one hybrid budget (η, κ) (observation members use (0, κ), action members (η, 0)): uniform noise, every stored "
    "learned attacker of the budget sampling and with its mean action, the co-trained adversary, white-box MAD and "
    "critic PGD, Robust Sarsa, and a gradient-free search. Worst case: each seed's lowest member mean, aggregated "
    "over seeds by IQM (with fewer than four seeds, the mean) and median. Most often worst: the member worst for "
    "the most seeds. Strongest single attack: the member with the lowest IQM of its own per-seed means (at or above "
    "the worst case, which may take another member per seed). CVaR10: per seed the lowest, over members, mean of "
    "the worst 10% of a member's episodes, then the IQM over seeds. AUC: the area under the IQM worst case against "
    "the budget (trapezoid rule over the stored budgets, divided by their range, so it is a mean return over that "
    "range); '—' with one budget. Portfolio: its version, optimisation scale and the first characters of its "
    "definition's hash; verdicts of different hashes are never pooled. Tables 2-5 keep the paper's protocol.")


def _rnd(x) -> float:
    return round(float(x), DECIMALS) + 0.0


def prepare_verdicts(robustness: pd.DataFrame, runs: pd.DataFrame | None = None) -> pd.DataFrame:
    """The verdicts the report reads: of completed runs, budgets rounded, one per run and cell."""
    if robustness is None or robustness.empty:
        return pd.DataFrame(columns=list(CELL) + ["run_id", "seed", "worst_attack", "worst_mean", "cvar10", "members"])
    df = robustness.copy()
    df = df[~df["run_id"].astype(str).isin(unfinished_runs(runs))]
    for col in ("train_eta", "train_kappa", "eta", "kappa"):
        df[col] = df[col].fillna(0.0).astype(float).round(DECIMALS) + 0.0
    df["scale"] = df["scale"].fillna("?")
    df["version"] = df["version"].fillna("?")
    df = df.sort_values("created").drop_duplicates(list(CELL) + ["run_id"], keep="last")
    return df.reset_index(drop=True)


def _member_means(members_col) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {}
    for members in members_col:
        for name, m in (members or {}).items():
            if "absent" not in m:
                out.setdefault(name, []).append(float(m["mean"]))
    return out


def portfolio_frame(robustness: pd.DataFrame, runs: pd.DataFrame | None = None) -> pd.DataFrame:
    """One row per cell (see the module docstring), with every number the table and figure show."""
    df = prepare_verdicts(robustness, runs)
    rows = []
    for key, sub in df.groupby(list(CELL), sort=False):
        cell = dict(zip(CELL, key))
        worst = sub["worst_mean"].astype(float).to_numpy()
        means = _member_means(sub["members"])
        # a member counts for the strongest single attack only where every seed has it
        full = {n: v for n, v in means.items() if len(v) == len(sub)}
        scored = {n: iqm(v) for n, v in (full or means).items()}
        strongest = min(scored, key=scored.get) if scored else None
        counts = Counter(sub["worst_attack"].astype(str))
        top = max(counts.values())
        most = min((n for n, c in counts.items() if c == top), key=lambda n: scored.get(n, np.inf))
        absent = sorted({n for members in sub["members"] for n, m in (members or {}).items() if "absent" in m})
        eta, kappa = cell["eta"], cell["kappa"]
        rows.append({**cell, "ratio": _rnd(kappa / eta) if eta > 0 else np.inf, "n_seeds": len(sub),
                     "worst_iqm": iqm(worst), "worst_median": float(np.median(worst)), "worst_min": float(worst.min()),
                     "worst_max": float(worst.max()), "most_often_worst": most, "most_often_count": top,
                     "strongest_attack": strongest, "strongest_iqm": scored.get(strongest, np.nan),
                     "cvar10_iqm": iqm(sub["cvar10"].astype(float).to_numpy()), "absent_members": ",".join(absent),
                     "auc": np.nan, "auc_budgets": 0})
    out = pd.DataFrame(rows, columns=COLUMNS)
    if out.empty:
        return out
    series = [c for c in CELL if c not in ("eta", "kappa")] + ["ratio"]
    for _, sub in out.groupby(series, sort=False):
        x = sub["eta"].to_numpy(float) if np.isfinite(sub["ratio"].iloc[0]) else sub["kappa"].to_numpy(float)
        order = np.argsort(x)
        x, y = x[order], sub["worst_iqm"].to_numpy(float)[order]
        if len(x) >= 2 and x[-1] > x[0]:
            out.loc[sub.index, "auc"] = float(np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2) / (x[-1] - x[0]))
        out.loc[sub.index, "auc_budgets"] = len(x)
    method_rank = {m: i for i, m in enumerate(order_methods(out["method"]))}
    task_rank = {t: i for i, t in enumerate(order_tasks(out["task"]))}
    out = out.assign(_t=out["task"].map(task_rank), _m=out["method"].map(method_rank))
    return out.sort_values(["_t", "threat", "portfolio", "_m", "train_eta", "train_kappa", "eta", "kappa"]) \
        .drop(columns=["_t", "_m"]).reset_index(drop=True)


def _fmt(x, digits: int = 1) -> str:
    return MISSING if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def portfolio_label(r) -> str:
    return f"v{r.version} {r.scale} {str(r.portfolio)[:8]}"


def portfolio_display(frame: pd.DataFrame) -> pd.DataFrame:
    """The table shown in the report: a row per cell."""
    rows = []
    for r in frame.itertuples(index=False):
        rows.append({"Task": r.task, "Method (trained at)": f"{label(r.method)} ({fmt_budget(r.train_eta, r.train_kappa)})",
                     "Threat": r.threat, "Portfolio": portfolio_label(r), "Budget": fmt_budget(r.eta, r.kappa),
                     "Seeds": int(r.n_seeds), "Worst case IQM": _fmt(r.worst_iqm), "median": _fmt(r.worst_median),
                     "Most often worst": f"{r.most_often_worst} ({int(r.most_often_count)}/{int(r.n_seeds)})",
                     "Strongest single attack": (f"{r.strongest_attack} ({_fmt(r.strongest_iqm)})"
                                                 if isinstance(r.strongest_attack, str) else MISSING),
                     "CVaR10 IQM": _fmt(r.cvar10_iqm),
                     "AUC": _fmt(r.auc) if r.auc_budgets >= 2 else MISSING})
    return pd.DataFrame(rows)


# -- the figure -------------------------------------------------------------------------------------

THIN = ("1", "2", "3", "4", "+", "x", "|", "_")  # line-only markers: drawn thicker


def _marker(member: str) -> tuple[str, bool]:
    """(matplotlib marker, filled) of a member: its attack kind's marker; hollow where it acts with its mean."""
    from asabench.report.style import ATTACK_STYLE

    kind, _, mode = member.partition(":")
    return ATTACK_STYLE.get(kind, ("#7f7f7f", "-", "o"))[2], mode != "mean"


def chosen_portfolio(frame: pd.DataFrame, task: str, threat: str) -> str | None:
    """The portfolio hash a figure panel draws: the one with the most cells (ties: the newest version)."""
    sub = frame[(frame["task"] == task) & (frame["threat"] == threat)]
    if sub.empty:
        return None
    counts = sub.groupby(["portfolio", "version"]).size().reset_index(name="n")
    return str(counts.sort_values(["n", "version"], ascending=False).iloc[0]["portfolio"])


def fig_portfolio(frame: pd.DataFrame, out_dir, stamp: str = "") -> list:
    """Per task with verdicts: return against budget per method (and training budget), the IQM
    over seeds of the per-seed worst case as a line (bars: the seeds' range), and at each point the
    strongest single attack marked at its own IQM (its marker: which attack; joined to the line by a
    dotted stem). One panel per threat model. Tasks without verdicts get no file."""
    from matplotlib.lines import Line2D

    from asabench.report.style import fig_name, method_color, new_figure, save, shades

    files = []
    if frame.empty:
        return files
    for task in order_tasks(frame["task"]):
        threats = [t for t in ("multiplicative", "additive") if ((frame["task"] == task) & (frame["threat"] == t)).any()]
        fig, axes = new_figure(len(threats), width=4.6, height=3.4, sharey=True)
        used, notes = {}, []
        for ax, threat in zip(axes, threats):
            phash = chosen_portfolio(frame, task, threat)
            sub = frame[(frame["task"] == task) & (frame["threat"] == threat) & (frame["portfolio"] == phash)]
            notes.append(f"{threat}: portfolio {portfolio_label(sub.iloc[0])}")
            groups = list(sub.groupby(["method", "train_eta", "train_kappa", "ratio"], sort=False))
            grid = np.unique(sub["eta"].to_numpy(float))
            by_method: dict[str, int] = Counter(k[0] for k, _ in groups)
            seen: Counter = Counter()
            for i, ((method, te, tk, ratio), pts) in enumerate(groups):
                pts = pts.sort_values("eta")
                color = shades(method_color(method), by_method[method])[seen[method]]
                seen[method] += 1
                x = pts["eta"].to_numpy(float) if np.isfinite(ratio) else pts["kappa"].to_numpy(float)
                gaps = np.diff(grid)
                x = x + (0.25 * (gaps.min() if gaps.size else 0.05) / max(len(groups), 1)) * (i - (len(groups) - 1) / 2)
                y = pts["worst_iqm"].to_numpy(float)
                lo, hi = y - pts["worst_min"].to_numpy(float), pts["worst_max"].to_numpy(float) - y
                name = f"{label(method)} ({fmt_budget(te, tk)})" + ("" if ratio == 1 else f", κ/η = {ratio:g}")
                ax.errorbar(x, y, yerr=np.vstack([np.maximum(lo, 0), np.maximum(hi, 0)]), color=color, marker="o",
                            ms=3, lw=1.5, capsize=2, label=name, zorder=3)
                for xi, yi, member, si in zip(x, y, pts["strongest_attack"], pts["strongest_iqm"].to_numpy(float)):
                    if not isinstance(member, str) or not np.isfinite(si):
                        continue
                    mk, filled = _marker(member)
                    ax.plot([xi, xi], [yi, si], color=color, lw=0.8, ls=":", zorder=2)
                    ax.plot([xi], [si], marker=mk, ms=7, color=color, mfc=color if filled else "white",
                            mew=2.0 if mk in THIN else 1.2, ls="none", zorder=4)
                    used[member] = (mk, filled)
            ax.set_xticks(grid, [f"{g:g}" for g in grid])
            ax.set_xlabel("budget η = κ" + ("" if (sub["ratio"] == 1).all() else " (η; κ by its ratio)"))
            ax.set_ylabel("episode return")
            ax.set_title(f"{threat} threat model", fontsize=9)
            values = sub[["worst_min", "strongest_iqm"]].to_numpy(float)
            if np.nanmin(values) >= 0:  # DM Control returns: from 0 up (a range of zeros still gets an axis)
                ax.set_ylim(0.0, max(ax.get_ylim()[1], 1.0))
        handles, labels_ = axes[0].get_legend_handles_labels()
        for h, lab in zip(*axes[-1].get_legend_handles_labels()):
            if lab not in labels_:
                handles.append(h), labels_.append(lab)
        marks = [Line2D([], [], marker=mk, color="#444444", mfc="#444444" if filled else "white", ls="none", ms=7,
                        mew=2.0 if mk in THIN else 1.2) for mk, filled in used.values()]
        fig.legend(handles + marks, labels_ + [f"strongest single: {m}" for m in used], loc="outside right center",
                   frameon=False, fontsize=7)
        fig.suptitle(f"Worst case over the attack portfolio — {task}")
        caption = (f"Worst case over the attack portfolio, {task} (beyond the paper): per method (and training "
                   "budget), the IQM over seeds of each seed's worst member mean against the portfolio budget "
                   "(bars: the range over seeds; methods dodged along x). At each point the strongest single attack "
                   "(the member whose own IQM over seeds is lowest) is marked at its IQM, joined to the worst case "
                   "by a dotted stem; hollow markers: a learned attacker acting with its mean. "
                   + "; ".join(notes) + ".")
        files.append(save(fig, Path(out_dir) / fig_name("portfolio", task), "portfolio", task, caption, stamp))
    return files
