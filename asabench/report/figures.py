"""The paper's Figures 3-8 from registry frames (matplotlib, Agg).  One PNG per figure and task.

Each function takes the frames (evaluations may also be a prepared :class:`CellIndex`), writes
``fig<N>_<task>.png`` into ``out_dir`` and returns the :class:`FigureFile` list; a figure (or a
task of it) without data still gets a PNG saying so, returned with ``empty=True``.
Evaluation values follow the paper's protocol: mean ± std of the median-performing seed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import matplotlib.colors as mcolors
from matplotlib.transforms import offset_copy
import numpy as np
import pandas as pd

from asabench.methods import METHODS
from asabench.report.common import (as_cells, fmt_budget, label, max_return, order_tasks, prepare_curves,
                                    resolve_table_budget, unfinished_runs)
from asabench.report.series import (CROSS_TYPE, PPO_ATTACKS, SAME_TYPE, cross_type_grid, curve_kind,
                                    SEED_LINES_MAX, curve_runs, model_change_points, ppo_attack_points, same_type_grid)
from asabench.report.style import (ATTACK_STYLE, FigureFile, empty_panel, fig_name, heatmap, method_color,
                                   new_figure, placeholder, save, shades, steps_axis)

PROTOCOL = "median-performing seed, mean ± std over its evaluation episodes"
# Methods whose adversary learns in its own phases: their curves' steps count both players'.
LEARNED_ADVERSARY = frozenset(m.name for m in METHODS.values() if m.learned)
# How far under a curve panel's bottom edge its legend starts: below the tick labels, the axis
# label and the "1e8" offset text.
LEGEND_DROP_PT = 30
LEGEND_TWO_COLUMNS_MAX_CHARS = 16  # "η = 0.05 (n=10)" fits two abreast in a 3.3-inch panel


def _tasks(frame: pd.DataFrame, tasks) -> list[str]:
    if tasks is not None:
        return list(tasks)
    return order_tasks(frame["task"].dropna().unique()) if not frame.empty else []


# What an empty figure waits for, and a command that fills it (the placeholder and "Missing results" say it).
NEEDS = {
    "fig3": "needs learning curves of PPO, NR-PPO or ATLA-PPO runs (asabench train)",
    "fig4": "needs NR-PPO or ATLA-PPO evaluated at several budgets of their own attack type "
            "(asabench cross-evaluate --method nr,atla --attack co-trained)",
    "fig5": "needs NR-PPO or ATLA-PPO evaluated under the other attack type "
            "(asabench cross-evaluate --method nr --attack obs --train-attackers)",
    "fig6": "needs PPO evaluated under attacks at several budgets "
            "(asabench cross-evaluate --method ppo --attack random-hybrid,hybrid --train-attackers)",
    "fig7": "needs learning curves of N-HYBRID-PPO or ASA-PPO runs (asabench train)",
    "fig8": "needs clean evaluations at other masses or dampings "
            "(asabench cross-evaluate --attack none --mass-scales 0.5,2 --damping-scales 0.5,2)",
}


def _per_task(prefix: str, out_dir: Path, tasks: list[str], draw, stamp: str = "") -> list[FigureFile]:
    """Call draw(task, path) per task (it returns a FigureFile or None for no data)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    needs = NEEDS.get(prefix, "")
    if not tasks:
        return [placeholder(out_dir / fig_name(prefix, None), prefix, None, f"Figure {prefix[3:]} — no tasks",
                            f"Figure {prefix[3:]}: no data in registry for this figure; {needs}.", needs, stamp)]
    files = []
    for task in tasks:
        path = out_dir / fig_name(prefix, task)
        got = draw(task, path)
        files.append(got or placeholder(path, prefix, task, f"Figure {prefix[3:]} — {task}",
                                        f"Figure {prefix[3:]}, {task}: no data in registry for this figure; {needs}.",
                                        needs, stamp))
    return files


def std_bars(means, stds, top: float) -> np.ndarray:
    """Error bars of mean ± std cut at the return range [0, top]: a DM Control return cannot leave it,
    and a symmetric std bar of a bimodal seed (balanced in some episodes, fallen in others) does."""
    means, stds = np.asarray(means, float), np.asarray(stds, float)
    low = means - np.clip(means - stds, 0.0, top)
    high = np.clip(means + stds, 0.0, top) - means
    return np.vstack([np.maximum(low, 0.0), np.maximum(high, 0.0)])


def dodge(xs, n: int, i: int, grid, share: float = 0.35) -> np.ndarray:
    """Series i of n shifted along x so that their markers and bars sit side by side: together they
    take `share` of the smallest gap between the panel's x values (`grid`, every series' x), so that
    each series moves by the same step whichever x values it has."""
    gaps = np.diff(np.unique(np.asarray(grid, float)))
    step = share * (gaps.min() if gaps.size else 0.1) / max(n, 1)
    return np.asarray(xs, float) + step * (i - (n - 1) / 2)


# -- Figures 3 and 7: learning curves ----------------------------------------------------------

def seed_legend(name: str, y: np.ndarray, note: str = "") -> str:
    """"η = 0.05 (n=3)", or "(n=3, 2 at the end)" when some runs stop before the last step."""
    n, last = len(y), int(np.sum(~np.isnan(y[:, -1]))) if len(y) else 0
    return f"{name} (n={n}{'' if last == n else f', {last} at the end'}{note})"


def _draw_runs(ax, x, y, color, ls, label):
    """The mean over runs (thick) with each run thin, or with more than SEED_LINES_MAX runs the
    interquartile band: a mean ± std band of 3 seeds spills outside the values a task can give.
    Where only some runs reach, the mean is drawn faint: it is the mean of those runs, and a
    step in it there comes from who is left, not from learning."""
    count = np.sum(~np.isnan(y), axis=0)
    mean = np.full(len(x), np.nan)
    np.divide(np.nansum(y, axis=0), count, out=mean, where=count > 0)
    full = count == len(y)
    ax.plot(x, np.where(full, mean, np.nan), color=color, lw=1.6, ls=ls, label=label)
    if not full.all():
        # One point of overlap each side, so the faint stretch joins the full one.
        near = ~full
        near[1:] |= ~full[:-1]
        near[:-1] |= ~full[1:]
        ax.plot(x, np.where(near, mean, np.nan), color=color, lw=1.6, ls=ls, alpha=0.35)
    if len(y) <= SEED_LINES_MAX:
        for row in y:
            ax.plot(x, row, color=color, lw=0.7, ls=ls, alpha=0.45)
    else:
        ax.fill_between(x, np.nanpercentile(y, 25, axis=0), np.nanpercentile(y, 75, axis=0),
                        color=color, alpha=0.18, lw=0)


def _curves(curves, out_dir, prefix, methods, tasks, runs, title, stamp="") -> list[FigureFile]:
    df = prepare_curves(curves, runs)
    # A paused or failed run's curve ends early; draw it dashed so nobody reads it as final.
    unfinished = unfinished_runs(runs)

    def draw(task, path):
        sub_t = df[df["task"] == task] if not df.empty else df
        if sub_t.empty or not sub_t["method"].isin(methods).any():
            return None
        # Each budget adds a legend row under its panel; grow the figure so the panels keep their height.
        rows = max((sub_t[sub_t["method"] == m][["eta", "kappa"]].drop_duplicates().shape[0] for m in methods),
                   default=1)
        fig, axes = new_figure(len(methods), width=3.3, height=2.8 + 0.17 * max(0, rows - 1), sharey=True)
        kinds, dashed, partial = {}, False, False
        for ax, method in zip(axes, methods):
            sub = sub_t[sub_t["method"] == method]
            kind = curve_kind(sub) if not sub.empty else "eval"
            sub = sub[sub["kind"] == kind]
            ax.set_title(label(method))
            if sub.empty:
                empty_panel(ax, "no runs")
                continue
            kinds[method] = kind
            budgets = sorted({(e, k) for e, k in zip(sub["eta"], sub["kappa"])}, key=lambda b: (max(b), b))
            for color, (eta, kappa) in zip(shades(method_color(method), len(budgets)), budgets):
                pts = sub[(sub["eta"] == eta) & (sub["kappa"] == kappa)]
                x, y = curve_runs(pts)
                open_ = bool(unfinished & set(pts["run_id"].astype(str)))
                dashed |= open_
                partial |= bool(np.isnan(y).any())
                _draw_runs(ax, x, y, color, "--" if open_ else "-",
                           seed_legend(fmt_budget(eta, kappa), y, ", unfinished" if open_ else ""))
            ax.set_xlabel("environment steps (both players')" if method in LEARNED_ADVERSARY else "environment steps")
            ax.set_ylabel("episode return" + (" (clean eval)" if kind == "eval" else " (training, attacked)"))
            ax.yaxis.set_tick_params(labelleft=True)
            steps_axis(ax)
            # Under the panel: seed lines fill every corner of it, so no spot inside stays clear.
            # Two columns only for many short labels: wider than its panel, a legend runs into the next.
            labels = ax.get_legend_handles_labels()[1]
            ncols = 2 if len(labels) > 2 and max(map(len, labels)) <= LEGEND_TWO_COLUMNS_MAX_CHARS else 1
            ax.legend(loc="upper center", bbox_to_anchor=(0.5, 0.0), frameon=False, ncols=ncols,
                      bbox_transform=offset_copy(ax.transAxes, fig=fig, y=-LEGEND_DROP_PT, units="points"))
        fig.suptitle(f"{title} — {task}")
        train_only = [label(m) for m, k in kinds.items() if k == "train"]
        caption = (f"{title}, {task}: one panel per method, one colour per training budget; the thick line is the "
                   f"mean over seeds (n in the legend) of clean deterministic evaluation returns, thin lines are "
                   f"the seeds themselves (with more than {SEED_LINES_MAX} seeds, a band from the 25th to the "
                   "75th percentile instead)")
        if partial:
            caption += "; where only some seeds reach, the mean is drawn faint"
        caption += (f"; {', '.join(train_only)}: no evaluation points, so training-episode returns under the "
                    "training adversary are shown." if train_only else ".")
        learned = [m for m in methods if m in LEARNED_ADVERSARY and m in kinds]
        if learned:
            shares = sorted({sh for m in learned for sh in _protagonist_shares(runs, task, m)})
            part = (f"{shares[0]:.0%} of them" if len(shares) == 1 else
                    f"{' to '.join(f'{x:.0%}' for x in (shares[0], shares[-1]))} of them, by run" if shares
                    else "its own phases only")
            caption += (f" For {', '.join(label(m) for m in learned)} the steps count both players' phases, which "
                        f"alternate: the protagonist learned in {part}.")
        if dashed:
            caption += " Dashed: runs not completed (paused or failed), whose curves stop early."
        return save(fig, path, prefix, task, caption, stamp)

    return _per_task(prefix, out_dir, _tasks(df, tasks), draw, stamp)


def _protagonist_shares(runs, task, method) -> set[float]:
    """The share of a run's steps in the protagonist's phases, per distinct config of the runs."""
    if runs is None or runs.empty or "config_json" not in runs:
        return set()
    import json

    sel = runs[(runs["kind"] == "train") & (runs["task"] == task) & (runs["method"] == method)]
    shares = set()
    for text in sel["config_json"].dropna():
        cfg = json.loads(text)
        p, a = int(cfg.get("protagonist_phase", 1)), int(cfg.get("adversary_phase", 1))
        if p + a > 0:
            shares.add(round(p / (p + a), 4))
    return shares


def fig3_learning_curves(curves, out_dir, tasks=None, runs=None, stamp="") -> list[FigureFile]:
    """Figure 3: PPO, NR-PPO and ATLA-PPO learning curves at each training budget."""
    return _curves(curves, out_dir, "fig3", ("ppo", "nr", "atla"), tasks, runs, "Learning curves", stamp)


def fig7_hybrid_curves(curves, out_dir, tasks=None, runs=None, stamp="") -> list[FigureFile]:
    """Figure 7: N-HYBRID-PPO and ASA-PPO learning curves at each training budget."""
    return _curves(curves, out_dir, "fig7", ("nhybrid", "asa"), tasks, runs, "Learning curves, hybrid adversaries",
                   stamp)


# -- Figures 4 and 5: train budget x eval budget heatmaps --------------------------------------

def _grid_height(grids) -> float:
    """Figure height for heatmaps of (source, rows, cols, values) drawn transposed, as the paper
    does (x: training budget, y: evaluation budget): a few evaluation budgets make a strip."""
    return min(3.4, 1.8 + 0.4 * max(len(g[2]) for g in grids.values()))


def fig4_heatmaps(evaluations, out_dir, tasks=None, runs=None, stamp="") -> list[FigureFile]:
    """Figure 4: NR-PPO and ATLA-PPO against same-type attacks, training × evaluation budget."""
    cells = as_cells(evaluations, runs)

    def draw(task, path):
        grids = {m: same_type_grid(cells, task, m) for m in SAME_TYPE}
        if not any(np.isfinite(g[3]).any() for g in grids.values()):
            return None
        fig, axes = new_figure(2, width=3.4, height=_grid_height(grids))
        norm = mcolors.Normalize(0, max_return(runs, task))  # CartpoleBalance's 200, not 1000
        im = None
        for ax, (method, (src, rows, cols, vals)) in zip(axes, grids.items()):
            sym = SAME_TYPE[method][1]
            ax.set_title(f"{label(method)} vs {src} attack")
            if not np.isfinite(vals).any():
                empty_panel(ax)
                continue
            im = heatmap(ax, vals.T, cols, rows, "viridis", norm, ".0f", f"evaluation budget {sym}",
                         f"training budget {sym}")
        fig.colorbar(im, ax=axes, label="return (median seed)", shrink=0.9)
        fig.suptitle(f"Same-type attacks — {task}")
        srcs = ", ".join(f"{label(m)}: {g[0]}" for m, g in grids.items())
        caption = (f"Figure 4, {task}: return of protagonists (x: training budget, as in the paper) against an "
                   f"attack of the type they were trained for (y: evaluation budget; attack used — {srcs}; "
                   f"'co-trained' is the run's own adversary). Cell: {PROTOCOL} (mean shown). Hatched n/a: not "
                   "evaluated.")
        trained = {len(g[1]) for g in grids.values() if np.isfinite(g[3]).any()}
        if trained == {1}:  # the paper's figure spans five; a single strip reads as a drawing fault
            caption += (" Each panel is one column: the registry holds runs of one training budget only (the "
                        "paper trains five).")
        return save(fig, path, "fig4", task, caption, stamp)

    return _per_task("fig4", out_dir, _tasks(cells.rows, tasks), draw, stamp)


def fig5_transfer(evaluations, out_dir, tasks=None, runs=None, stamp="") -> list[FigureFile]:
    """Figure 5: NR-PPO under observation attacks and ATLA-PPO under action attacks, % vs Fig. 4."""
    cells = as_cells(evaluations, runs)
    def draw(task, path):
        grids = {m: cross_type_grid(cells, task, m) for m in CROSS_TYPE}
        finite = np.concatenate([g[3][np.isfinite(g[3])] for g in grids.values()])
        if finite.size == 0:
            return None
        lim = max(10.0, float(np.ceil(np.abs(finite).max() / 10.0) * 10.0))
        norm = mcolors.TwoSlopeNorm(vcenter=0.0, vmin=-lim, vmax=lim)
        fig, axes = new_figure(2, width=3.4, height=_grid_height(grids))
        im = None
        for ax, (method, (src, rows, cols, vals)) in zip(axes, grids.items()):
            tsym, esym = SAME_TYPE[method][1], CROSS_TYPE[method][1]
            ax.set_title(f"{label(method)} vs {CROSS_TYPE[method][0]} attack")
            if not np.isfinite(vals).any():
                empty_panel(ax)
                continue
            im = heatmap(ax, vals.T, cols, rows, "RdBu", norm, lambda v: f"{round(v):+d}%",  # no "-0%"
                         f"evaluation budget {esym}", f"training budget {tsym}")
        fig.colorbar(im, ax=axes, label="change vs same type (%)", shrink=0.9)
        fig.suptitle(f"Cross-type attacks — {task}")
        caption = (f"Figure 5, {task}: relative change (%) of the mean return under the other attack type "
                   "(NR-PPO under a learned observation attacker, ATLA-PPO under a learned action attacker) with respect "
                   "to Figure 4's value at the same training budget and the same numeric evaluation budget, both of "
                   "Figure 4's median seed; negative (red) = worse. Hatched n/a: either value missing.")
        return save(fig, path, "fig5", task, caption, stamp)

    return _per_task("fig5", out_dir, _tasks(cells.rows, tasks), draw, stamp)


# -- Figure 6: vulnerability of PPO ---------------------------------------------------------------

def fig6_vulnerability(evaluations, out_dir, tasks=None, runs=None, stamp="") -> list[FigureFile]:
    """Figure 6: non-robust PPO's return against each attack type as the budget grows."""
    cells = as_cells(evaluations, runs)

    def draw(task, path):
        series = {a: ppo_attack_points(cells, task, a) for a in PPO_ATTACKS}
        series = {a: p for a, p in series.items() if p}
        if not series:
            return None
        fig, (ax,) = new_figure(1, width=6.2, height=3.4)
        top = max_return(runs, task)
        clean = cells.get(task, "ppo", (0.0, 0.0), "none", (0.0, 0.0))
        if clean:
            ax.axhline(clean["mean"], color="black", ls="--", lw=1, label="no attack")
            ax.axhspan(max(clean["mean"] - clean["std"], 0.0), min(clean["mean"] + clean["std"], top),
                       color="black", alpha=0.07, lw=0, label="no attack ± std")
        ticks = sorted({p[0] for pts in series.values() for p in pts})
        n = len(series)
        for i, (attack, pts) in enumerate(series.items()):
            color, ls, marker = ATTACK_STYLE.get(attack, ("#7f7f7f", "-", "o"))
            x = dodge([p[0] for p in pts], n, i, ticks)
            means = [p[1]["mean"] for p in pts]
            # Dotted (random-noise) lines on top: they often run along a learned attack's line.
            ax.errorbar(x, means, yerr=std_bars(means, [p[1]["std"] for p in pts], top), color=color, ls=ls,
                        marker=marker, ms=4, lw=1.3, capsize=2, label=attack, zorder=3 if ls == ":" else 2)
        ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
        ax.set_xlabel("attack budget (η for action, κ for observation, η = κ for hybrid attacks)")
        ax.set_ylabel("episode return")
        ax.set_title(f"Non-robust PPO under attack — {task}")
        ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
        caption = (f"Figure 6, {task}: return of non-robust PPO against each attack type vs. the attack budget "
                   f"({PROTOCOL}; lower means a stronger attacker). Points are dodged along x for "
                   f"readability; bars are ± std cut at the return range [0, {top:g}]; the dashed line and band are the "
                   "clean return.")
        return save(fig, path, "fig6", task, caption, stamp)

    return _per_task("fig6", out_dir, _tasks(cells.rows, tasks), draw, stamp)


# -- Figure 8: model changes -------------------------------------------------------------------

def fig8_model_change(evaluations, out_dir, tasks=None, runs=None,
                      table_budget: Mapping[str, float] | None = None, stamp="") -> list[FigureFile]:
    """Figure 8: return vs mass scale and vs damping scale (no attack), per method at the table budget."""
    cells = as_cells(evaluations, runs)
    tbud = resolve_table_budget(table_budget)

    def draw(task, path):
        methods = ("ppo", "na", "nr", "atla", "nhybrid", "asa")
        data = {s: {m: model_change_points(cells, task, m, s, tbud) for m in methods}
                for s in ("mass_scale", "damping_scale")}
        if not any(p for d in data.values() for p in d.values()):
            return None
        fig, axes = new_figure(2, width=3.5, height=3.0, sharey=True)  # one return scale: mass vs damping compare
        top = max_return(runs, task)
        flat = []
        for ax, (scale, per) in zip(axes, data.items()):
            name = scale.split("_")[0]
            ax.set_title(f"{name} scale")
            if not any(per.values()):
                empty_panel(ax, f"no {name}-scale evaluations")
                continue
            if _unchanged(per):  # e.g. CartpoleBalance, whose joints have almost no damping to scale
                flat.append(name)
                ax.text(0.5, 0.98, f"no return changes by 0.1% with the {name} scale", transform=ax.transAxes,
                        ha="center", va="top", fontsize=7, color="#a00000",
                        bbox=dict(facecolor="white", alpha=0.85, lw=0, pad=1.5))
            drawn = [m for m, pts in per.items() if pts]
            grid = [p[0] for m in drawn for p in per[m]]
            for i, method in enumerate(drawn):
                pts = per[method]
                means = [p[1]["mean"] for p in pts]
                ax.errorbar(dodge([p[0] for p in pts], len(drawn), i, grid), means,
                            yerr=std_bars(means, [p[1]["std"] for p in pts], top),
                            color=method_color(method), marker="o", ms=3.5, lw=1.3, capsize=2, label=label(method))
            ax.axvline(1.0, color="#999999", lw=0.8, ls=":")
            ax.set_xlabel(f"{name} scale (× nominal)")
            ax.set_ylabel("episode return")
        if flat:  # headroom for the note, which would hide the caps of the bars under it
            lo, hi = axes[0].get_ylim()
            axes[0].set_ylim(lo, hi + 0.12 * (hi - lo))
        handles, labels_ = [], []
        for ax in axes:
            for h, lab in zip(*ax.get_legend_handles_labels()):
                if lab not in labels_:
                    handles.append(h), labels_.append(lab)
        fig.legend(handles, labels_, loc="outside right center", frameon=False)
        fig.suptitle(f"Model changes, no attack — {task}")
        caption = (f"Figure 8, {task}: return of each method (trained at the table budget) when body masses "
                   f"(left) or joint damping (right) are scaled, no attack; {PROTOCOL}; bars cut at the return range "
                   f"[0, {top:g}], methods dodged along x.")
        if flat:
            caption += (f" Scaling the {' and '.join(flat)} changed no method's return by 0.1%: the model may have "
                        "(almost) none of it to scale (CartpoleBalance's joints have almost no damping), or no policy "
                        "is sensitive to it.")
        return save(fig, path, "fig8", task, caption, stamp)


    return _per_task("fig8", out_dir, _tasks(cells.rows, tasks), draw, stamp)


def _unchanged(per: Mapping[str, list]) -> bool:
    """Every method that has points scores within 0.1% of its own return at every scale."""
    means = [[p[1]["mean"] for p in pts] for pts in per.values() if len(pts) > 1]
    return bool(means) and all(np.ptp(m) <= 1e-3 * max(1.0, float(np.max(np.abs(m)))) for m in means)


# -- Beyond the paper: the players' PPO diagnostics --------------------------------------------

# Rows of the diagnostics figure: (y label, [(curve kind, line style)]).
DIAGNOSTICS = (("protagonist entropy", [("protagonist/entropy", "-")]),
               ("protagonist approx. KL", [("protagonist/approx_kl", "-")]),
               ("adversary entropy", [("adversary/entropy", "-")]),
               ("share of budget used", [("attack/obs_budget_used", "-"), ("attack/action_budget_used", "--")]))


def diagnostics_figures(curves, out_dir, tasks=None, runs=None, stamp="") -> list[FigureFile]:
    """Per task with stored diagnostics: each method's players over training.

    Rows: protagonist entropy and KL, adversary entropy, and the share of each budget the
    adversary used (mean |a_bar_s| and |a_bar_a|: the paper's balance claim). Columns: methods.
    Thin lines are seeds, thick their mean (see `_draw_runs`), coloured by training budget.
    Tasks without diagnostics get no file: older registries never stored them, and the paper
    has no such figure to leave a gap in.
    """
    from asabench.report.common import METHOD_ORDER

    all_kinds = [k for _, kinds in DIAGNOSTICS for k, _ in kinds]
    df = prepare_curves(curves, runs)
    df = df[df["kind"].isin(all_kinds)] if not df.empty else df
    files = []
    for task in _tasks(df, tasks):
        sub_t = df[df["task"] == task]
        methods = [m for m in METHOD_ORDER if m in set(sub_t["method"])]
        if not methods:
            continue
        rows = [(name, kinds) for name, kinds in DIAGNOSTICS if sub_t["kind"].isin([k for k, _ in kinds]).any()]
        fig, axes = new_figure(len(methods), width=2.9, height=2.1, nrows=len(rows))
        for r, (name, kinds) in enumerate(rows):
            for c, method in enumerate(methods):
                ax = axes[r * len(methods) + c]
                if r == 0:
                    ax.set_title(label(method))
                sub_m = sub_t[sub_t["method"] == method]
                if not sub_m["kind"].isin([k for k, _ in kinds]).any():
                    empty_panel(ax, "none")
                    continue
                budgets = sorted({(e, k) for e, k in zip(sub_m["eta"], sub_m["kappa"])}, key=lambda b: (max(b), b))
                for color, (eta, kappa) in zip(shades(method_color(method), len(budgets)), budgets):
                    for kind, ls in kinds:
                        pts = sub_m[(sub_m["kind"] == kind) & (sub_m["eta"] == eta) & (sub_m["kappa"] == kappa)]
                        if pts.empty:
                            continue
                        x, y = curve_runs(pts)
                        _draw_runs(ax, x, y, color, ls,
                                   seed_legend(fmt_budget(eta, kappa), y) if kind == kinds[0][0] else None)
                ax.set_ylabel(name, fontsize=8)
                steps_axis(ax)
                if r == len(rows) - 1:
                    ax.set_xlabel("environment steps (both players')" if method in LEARNED_ADVERSARY
                                  else "environment steps")
                if r == 0:
                    ax.legend(loc="best", frameon=False, fontsize=7)
        if any(len(kinds) > 1 for _, kinds in rows):  # which line of a budget row is which attack
            from matplotlib.lines import Line2D

            fig.legend([Line2D([], [], color="black", ls=ls) for _, ls in DIAGNOSTICS[-1][1]],
                       ["observation: mean |ā_s| (of κ)", "action: mean |ā_a| (of η)"],
                       loc="outside lower center", ncols=min(2, len(methods)), frameon=False)  # one column fits one panel
        fig.suptitle(f"Training diagnostics — {task}")
        caption = (f"Training diagnostics, {task} (beyond the paper): per method, each player's policy entropy and "
                   "the protagonist's approximate KL (means over an iteration's minibatch updates, at the iterations "
                   "where that player learned), and the share of its budget the adversary used: mean |a_bar_s| "
                   "(solid, of κ) and |a_bar_a| (dashed, of η) over the rollout. Thin lines are seeds (with more "
                   f"than {SEED_LINES_MAX}, an interquartile band), the thick line their mean. A collapsing entropy "
                   "or a KL spike marks where a run became unstable; the budget rows show whether a hybrid "
                   "adversary balances its two attacks.")
        files.append(save(fig, Path(out_dir) / fig_name("diagnostics", task), "diagnostics", task, caption, stamp))
    return files
