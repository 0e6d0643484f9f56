"""Statistics beyond the paper (Agarwal et al. 2021, via :mod:`asabench.stats`).

All scores are per-seed mean returns (one number per trained protagonist) of protagonists at the
table budget, each attack kind evaluated at its table budget (action-only (tb, 0),
observation-only (0, tb), hybrids (tb, tb), co-trained at the run's own training budget).

* IQM over seeds with a 95% stratified-bootstrap CI, per task (raw returns) and over all tasks
  (each task's returns divided by its maximum, the episode length: DM Control rewards lie in
  [0, 1] per env step; the bootstrap is stratified by task).
* Worst case per method: per seed, the lowest mean over every attack kind evaluated for it
  (``worst_case``); IQM [CI] of those per-seed worst cases, and the attack whose IQM is lowest.
* Probability of improvement P(ASA-PPO > baseline) with CI, on per-seed worst-case returns over
  the attack kinds evaluated for *both* methods on the task, excluding 'none' and 'co-trained'
  (a method-specific adversary), so both sides face the same attack set.  A seed lacking some of
  those attacks is scored on the ones it has.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import pandas as pd

from asabench.attacks import ATTACKS, PORTFOLIO_ONLY
from asabench.report.common import (MAX_RETURN, MISSING, CellIndex, attack_budget, budget_for, label,
                                    order_methods, train_budget)
from asabench.stats import iqm, poi_with_ci, stratified_bootstrap_ci, worst_case

ALL_TASKS = "all tasks (return / task maximum)"
REPS = 2000


def seed_scores(cells: CellIndex, task: str, method: str, attack: str, tb: float) -> dict[str, float]:
    train = train_budget(method, tb)
    return cells.seed_means(task, method, train, attack, attack_budget(attack, tb, train))


def attack_kinds(cells: CellIndex, task: str, method: str, tb: float) -> list[str]:
    """Attack kinds (in ATTACKS order) with results for the method at the table budget; the
    portfolio's own members are left to its table (report.robustness)."""
    return [a for a in ATTACKS if a not in PORTFOLIO_ONLY and seed_scores(cells, task, method, a, tb)]


def _matrix(per_task: list[dict[str, float]], scales: list[float] | None = None) -> np.ndarray:
    """(seeds, tasks) scores from {run id: score} per task, each task's divided by its scale,
    NaN-padded (tasks may have different seed counts)."""
    n = max([len(d) for d in per_task] + [1])
    m = np.full((n, len(per_task)), np.nan)
    for j, d in enumerate(per_task):
        vals = [d[s] for s in sorted(d)]
        m[: len(vals), j] = np.asarray(vals, dtype=float) / (scales[j] if scales else 1.0)
    return m


def _scales(tasks: list[str], max_returns: Mapping[str, float] | None) -> list[float]:
    """Each task's largest possible return (common.max_return), MAX_RETURN where not given."""
    return [float((max_returns or {}).get(t, MAX_RETURN)) for t in tasks]


def _ci(scores: np.ndarray, reps: int, seed: int) -> tuple[float, float, float]:
    return stratified_bootstrap_ci(scores, statistic=iqm, reps=reps, seed=seed)


def iqm_frame(cells: CellIndex, tasks: list[str], table_budget: Mapping[str, float],
              reps: int = REPS, seed: int = 0, max_returns: Mapping[str, float] | None = None) -> pd.DataFrame:
    rows = []
    methods = order_methods(cells.values("method"))
    for method in methods:
        kinds_by_task = {t: attack_kinds(cells, t, method, budget_for(t, table_budget)) for t in tasks}
        for attack in [a for a in ATTACKS if any(a in k for k in kinds_by_task.values())]:
            per_task = [seed_scores(cells, t, method, attack, budget_for(t, table_budget)) for t in tasks]
            for t, d in zip(tasks, per_task):
                if d:
                    pt, lo, hi = _ci(_matrix([d]), reps, seed)
                    rows.append(dict(scope=t, method=method, label=label(method), attack=attack,
                                     n_seeds=len(d), iqm=pt, lo=lo, hi=hi, normalised=False))
            if sum(bool(d) for d in per_task) > 1:
                pt, lo, hi = _ci(_matrix(per_task, _scales(tasks, max_returns)), reps, seed)
                rows.append(dict(scope=ALL_TASKS, method=method, label=label(method), attack=attack,
                                 n_seeds=sum(len(d) for d in per_task), iqm=pt, lo=lo, hi=hi, normalised=True))
    return pd.DataFrame(rows, columns=["scope", "method", "label", "attack", "n_seeds", "iqm", "lo", "hi",
                                       "normalised"])


def per_seed_worst(cells: CellIndex, task: str, method: str, tb: float, attacks: list[str]) -> dict[str, float]:
    by_attack = {a: seed_scores(cells, task, method, a, tb) for a in attacks}
    seeds = sorted({s for d in by_attack.values() for s in d})
    out = {}
    for s in seeds:
        vals = {a: d.get(s, np.nan) for a, d in by_attack.items()}
        if any(np.isfinite(v) for v in vals.values()):
            out[s] = worst_case(vals)[1]
    return out


def worst_frame(cells: CellIndex, tasks: list[str], table_budget: Mapping[str, float], iqms: pd.DataFrame,
                reps: int = REPS, seed: int = 0, max_returns: Mapping[str, float] | None = None) -> pd.DataFrame:
    rows = []
    for method in order_methods(cells.values("method")):
        per_task = []
        for t in tasks:
            tb = budget_for(t, table_budget)
            kinds = [a for a in attack_kinds(cells, t, method, tb) if a != "none"]
            d = per_seed_worst(cells, t, method, tb, kinds) if kinds else {}
            per_task.append(d)
            if not d:
                continue
            sub = iqms[(iqms["scope"] == t) & (iqms["method"] == method) & (iqms["attack"] != "none")]
            name, value = worst_case(dict(zip(sub["attack"], sub["iqm"])))
            pt, lo, hi = _ci(_matrix([d]), reps, seed)
            rows.append(dict(scope=t, method=method, label=label(method), worst_attack=name, worst_attack_iqm=value,
                             n_attacks=len(kinds), n_seeds=len(d), iqm=pt, lo=lo, hi=hi, normalised=False))
        if sum(bool(d) for d in per_task) > 1:
            pt, lo, hi = _ci(_matrix(per_task, _scales(tasks, max_returns)), reps, seed)
            rows.append(dict(scope=ALL_TASKS, method=method, label=label(method), worst_attack=None,
                             worst_attack_iqm=np.nan, n_attacks=None, n_seeds=sum(len(d) for d in per_task),
                             iqm=pt, lo=lo, hi=hi, normalised=True))
    df = pd.DataFrame(rows, columns=["scope", "method", "label", "worst_attack", "worst_attack_iqm", "n_attacks",
                                     "n_seeds", "iqm", "lo", "hi", "normalised"])
    order = {s: i for i, s in enumerate(list(tasks) + [ALL_TASKS])}
    return df.sort_values("scope", key=lambda c: c.map(order), kind="stable").reset_index(drop=True)


def poi_frame(cells: CellIndex, tasks: list[str], table_budget: Mapping[str, float], target: str = "asa",
              reps: int = REPS, seed: int = 0, max_returns: Mapping[str, float] | None = None) -> pd.DataFrame:
    rows = []
    scale = _scales(tasks, max_returns)
    for base in [m for m in order_methods(cells.values("method")) if m != target]:
        xs, ys, used = [], [], []
        for t in tasks:
            tb = budget_for(t, table_budget)
            common = sorted(set(attack_kinds(cells, t, target, tb)) & set(attack_kinds(cells, t, base, tb))
                            - {"none", "co-trained"}, key=list(ATTACKS).index)
            x = per_seed_worst(cells, t, target, tb, common) if common else {}
            y = per_seed_worst(cells, t, base, tb, common) if common else {}
            xs.append(x), ys.append(y), used.append(common)
            if x and y:
                p, lo, hi = poi_with_ci(_matrix([x]), _matrix([y]), reps=reps, seed=seed)
                rows.append(dict(scope=t, target=target, baseline=base, label=label(base), poi=p, lo=lo, hi=hi,
                                 n_target=len(x), n_baseline=len(y), attacks=",".join(common)))
        if sum(bool(x and y) for x, y in zip(xs, ys)) > 1:
            p, lo, hi = poi_with_ci(_matrix(xs, scale), _matrix(ys, scale), reps=reps, seed=seed)
            rows.append(dict(scope=ALL_TASKS, target=target, baseline=base, label=label(base), poi=p, lo=lo, hi=hi,
                             n_target=sum(map(len, xs)), n_baseline=sum(map(len, ys)), attacks="per task"))
    return pd.DataFrame(rows, columns=["scope", "target", "baseline", "label", "poi", "lo", "hi", "n_target",
                                       "n_baseline", "attacks"])


def _fmt_ci(pt, lo, hi, digits: int) -> str:
    if not np.isfinite(pt):
        return MISSING
    return f"{pt:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def iqm_display(iqms: pd.DataFrame) -> dict[str, pd.DataFrame]:
    """Per scope: a row per method, a column per attack kind, "IQM [lo, hi]"."""
    out = {}
    for scope, sub in iqms.groupby("scope", sort=False):
        attacks = [a for a in ATTACKS if a in set(sub["attack"])]
        rows = []
        for method in order_methods(sub["method"]):
            s = sub[sub["method"] == method].set_index("attack")
            row = {"Method": label(method)}
            for a in attacks:
                row[a] = (_fmt_ci(s.at[a, "iqm"], s.at[a, "lo"], s.at[a, "hi"], 3 if s.at[a, "normalised"] else 0)
                          if a in s.index else MISSING)
            rows.append(row)
        out[scope] = pd.DataFrame(rows)
    return out


def worst_display(worst: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for r in worst.itertuples(index=False):
        d = 3 if r.normalised else 0
        rows.append({"Scope": r.scope, "Method": r.label,
                     "worst attack (lowest IQM)": r.worst_attack if isinstance(r.worst_attack, str) else MISSING,
                     "its IQM": MISSING if not np.isfinite(r.worst_attack_iqm) else f"{r.worst_attack_iqm:.0f}",
                     "per-seed worst case: IQM [95% CI]": _fmt_ci(r.iqm, r.lo, r.hi, d),
                     "attacks": MISSING if r.n_attacks is None or pd.isna(r.n_attacks) else int(r.n_attacks),
                     "seeds": int(r.n_seeds)})
    return pd.DataFrame(rows)


def poi_display(pois: pd.DataFrame) -> pd.DataFrame:
    if pois.empty:
        return pd.DataFrame()
    scopes = list(dict.fromkeys(pois["scope"]))
    rows = []
    for base in order_methods(pois["baseline"]):
        s = pois[pois["baseline"] == base].set_index("scope")
        row = {"P(ASA-PPO > X)": label(base)}
        for sc in scopes:
            row[sc] = _fmt_ci(s.at[sc, "poi"], s.at[sc, "lo"], s.at[sc, "hi"], 2) if sc in s.index else MISSING
        rows.append(row)
    return pd.DataFrame(rows)
