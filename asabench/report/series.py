"""The numbers behind Figures 3-8 (pure pandas/numpy; :mod:`.figures` only draws them).

Evaluation values are median-seed cells of a :class:`~asabench.report.common.CellIndex`
(mean ± std of the median-performing seed); learning curves are the mean over seeds, with each seed (or an interquartile band).
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import pandas as pd

from asabench.attacks import ATTACKS
from asabench.report.common import CellIndex, budget_for, train_budget
from asabench.stats import relative_change

SAME_TYPE = {"nr": ("action", "η"), "atla": ("obs", "κ")}
CROSS_TYPE = {"nr": ("obs", "κ"), "atla": ("action", "η")}
# Figure 6 draws whichever of these the registry has against PPO (the suites' [attacks] fig6 list
# says which are evaluated); one-sided random noise shows what a learned one-sided attack adds.
PPO_ATTACKS = ("random-hybrid", "random-action", "random-obs", "action", "obs", "naive-hybrid", "hybrid", "mad",
               "critic", "mad-hybrid", "critic-hybrid", "mad-pgd", "critic-pgd", "mad-pgd-hybrid", "critic-pgd-hybrid",
               "sarsa-obs", "sarsa-hybrid", "search-obs", "search-action", "search-hybrid")


# Up to this many seeds a learning-curve figure draws every seed; beyond it, the interquartile band.
SEED_LINES_MAX = 5


def curve_runs(points: pd.DataFrame):
    """(step, value) curves of several runs on one grid -> (steps, values of shape (runs, steps)).

    Each run is linearly interpolated onto the union of all steps, inside its own step range only
    (NaN outside, so a shorter run does not pull the mean down).
    """
    grid = np.unique(points["step"].to_numpy(float))
    ys = [np.interp(grid, g["step"].to_numpy(float), g["value"].to_numpy(float), left=np.nan, right=np.nan)
          for _, g in points.groupby("run_id")]
    return grid, np.vstack(ys)


def curve_mean_std(points: pd.DataFrame):
    """Mean and std over runs of (step, value) curves -> (steps, mean, std, number of runs)."""
    grid, y = curve_runs(points)
    return grid, np.nanmean(y, axis=0), np.nanstd(y, axis=0), len(y)


def curve_kind(points: pd.DataFrame) -> str:
    """'eval' (clean deterministic evaluation) if any such point exists, else 'train'."""
    return "eval" if (points["kind"] == "eval").any() else "train"


def same_type_source(cells: CellIndex, task: str, method: str) -> str:
    """The attack of Fig. 4: the run's own ('co-trained') adversary if evaluated, else a fresh learned one."""
    if cells.values("seed", task=task, method=method, attack="co-trained"):
        return "co-trained"
    return SAME_TYPE[method][0]


def _pair(method: str, b: float, cross: bool = False) -> tuple[float, float]:
    action = (method == "nr") != cross
    return (b, 0.0) if action else (0.0, b)


def _budgets(cells: CellIndex, task: str, method: str, attack: str, cross: bool) -> list[float]:
    action = (method == "nr") != cross
    col, other = ("eta", "kappa") if action else ("kappa", "eta")
    return [b for b in cells.values(col, task=task, method=method, attack=attack, **{other: 0.0}) if b > 0]


def same_type_grid(cells: CellIndex, task: str, method: str):
    """Fig. 4 for nr or atla -> (attack, train budgets (rows), eval budgets (cols), median-seed means)."""
    src = same_type_source(cells, task, method)
    rows = [b for b in cells.values("train_eta" if method == "nr" else "train_kappa", task=task, method=method)
            if b > 0]
    cols = _budgets(cells, task, method, src, cross=False)
    vals = np.full((len(rows), len(cols)), np.nan)
    for i, r in enumerate(rows):
        for j, c in enumerate(cols):
            got = cells.get(task, method, _pair(method, r), src, _pair(method, c))
            vals[i, j] = got["mean"] if got else np.nan
    return src, rows, cols, vals


def cross_type_grid(cells: CellIndex, task: str, method: str):
    """Fig. 5: % change under the other attack type vs Fig. 4's value at the same budgets.

    nr victims under 'obs' (eval kappa), atla victims under 'action' (eval eta); the reference is the
    same-type attack at the same training budget and the same numeric evaluation budget. The change
    is one agent's: the seed that is the median of the reference cell, under both attacks (picking
    each cell's median apart could divide one seed's return by another's).
    """
    src, rows, _, _ = same_type_grid(cells, task, method)
    attack = CROSS_TYPE[method][0]
    cols = _budgets(cells, task, method, attack, cross=True)
    vals = np.full((len(rows), len(cols)), np.nan)
    for i, r in enumerate(rows):
        for j, c in enumerate(cols):
            ref = cells.get(task, method, _pair(method, r), src, _pair(method, c))
            got = cells.seed_means(task, method, _pair(method, r), attack, _pair(method, c, cross=True))
            if ref and ref["run_id"] in got:
                vals[i, j] = relative_change(got[ref["run_id"]], ref["mean"])
    return src, rows, cols, vals


def ppo_attack_points(cells: CellIndex, task: str, attack: str) -> list[tuple[float, dict]]:
    """Fig. 6: [(budget, median-seed cell)] of PPO under ``attack``; the budget is eta for action
    attacks, kappa for observation attacks and eta (= kappa) for hybrids."""
    df = cells.rows
    if df.empty:
        return []
    sub = df[(df["task"] == task) & (df["method"] == "ppo") & (df["attack"] == attack)
             & (df["mass_scale"] == 1.0) & (df["damping_scale"] == 1.0)]
    target = ATTACKS[attack].target
    keep = {"action": lambda e, k: k == 0, "obs": lambda e, k: e == 0}.get(target, lambda e, k: e == k)
    pairs = {(e, k) for e, k in zip(sub["eta"], sub["kappa"]) if keep(e, k)}
    pts = []
    for e, k in sorted(pairs, key=max):
        got = cells.get(task, "ppo", (0.0, 0.0), attack, (e, k))
        if got:
            pts.append((max(e, k), got))
    return pts


def model_change_points(cells: CellIndex, task: str, method: str, scale: str,
                        table_budget: Mapping[str, float]) -> list[tuple[float, dict]]:
    """Fig. 8: [(scale value, median-seed cell)], no attack, the other scale nominal; [] if only 1.0."""
    df = cells.rows
    if df.empty:
        return []
    train = train_budget(method, budget_for(task, table_budget))
    other = "damping_scale" if scale == "mass_scale" else "mass_scale"
    sub = df[(df["task"] == task) & (df["method"] == method) & (df["attack"] == "none")
             & (df["train_eta"] == train[0]) & (df["train_kappa"] == train[1]) & (df[other] == 1.0)
             & (df["eta"] == 0) & (df["kappa"] == 0)]
    out = []
    for v in sorted(sub[scale].unique()):
        kw = {"mass": v, "damping": 1.0} if scale == "mass_scale" else {"mass": 1.0, "damping": v}
        got = cells.get(task, method, train, "none", (0.0, 0.0), **kw)
        if got:
            out.append((float(v), got))
    return out if any(v != 1.0 for v, _ in out) else []
