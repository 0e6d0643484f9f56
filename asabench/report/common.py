"""Shared data preparation for the report: which evaluation rows count, and the paper's protocol.

The paper reports "mean ± std over 20 evaluation episodes of the median-performing seed".  A
*cell* is one (task, method, training budget, attack, evaluation budget, mass scale, damping
scale); :class:`CellIndex` groups the evaluation rows by cell once and, for a cell, picks the
median seed with :func:`asabench.stats.median_seed` over the seeds' mean returns and reports
that seed's mean ± std (population std of its episode returns, as stored by the registry).

Rows that enter a cell (see :func:`prepare_evaluations`):

* evaluations of runs (or attacker runs) the registry knows but that are not 'completed' are
  left out (a run reset with ``force`` may still carry evaluations of its previous weights);
* so are evaluations made more than ``CLOCK_SLACK_S`` before their run's (or attacker's) last
  stretch of training began: they scored weights that were trained further, or retrained,
  afterwards. Today only completed runs are evaluated and a (re)start drops the run's
  evaluations, so this catches rows that versions before 933a724 left in registries with
  segments (schema 2): an older registry's one backfilled segment cannot show a resume;
* so are rows whose learned attacker was trained against another victim than the row's run (a
  transfer attack, which `eval --attacker` allows): the tables and figures read "an attacker
  trained afresh against each protagonist", and a cell that took one for some methods only would
  not compare like with like. An attacker of the same victim trained at another budget stays:
  the evaluation budget bounds it all the same, and Figure 5's grid evaluates the cross-type
  attacker trained at the victim's own budget at every budget;
* so are rows under another protocol than the paper's: the additive observation threat model, or a
  learned attacker acting with its mean (`asabench robustness` makes both; its own table and figure
  read them from the robustness verdicts). Rows from before those existed have the defaults;
* a run with several rows for one cell keeps one: deterministic-policy rows before stochastic
  ones, the 'mjx' backend before others, the most episodes, then the *strongest* attacker (the
  lowest mean return; a victim is as robust as the best attacker found against it). Rows are
  kept per run, not per seed number: runs of two configs that share a seed number are two
  members of the cell (the report warns that it pools them).

Missing data stays missing: a cell without rows is ``None`` and is shown as "—", never 0.
Budgets are rounded to 6 decimals so that 0.1 and 0.1000000001 name the same cell; an absent
(None) budget means "no adversary" and is read as 0, as the registry documents.
"""

from __future__ import annotations

from typing import Iterable, Mapping

import numpy as np
import pandas as pd

from asabench.methods import METHODS
from asabench.stats import median_seed

PAPER_TASKS = ("PendulumSwingup", "FingerSpin", "CheetahRun")
DEFAULT_TABLE_BUDGET: dict[str, float] = {"PendulumSwingup": 0.05, "FingerSpin": 0.05, "CheetahRun": 0.10}
FALLBACK_BUDGET = 0.05
METHOD_ORDER = tuple(METHODS)  # ppo, na, nr, atla, nhybrid, asa
MAX_RETURN = 1000.0  # DM Control episodes of 1000 steps, reward in [0, 1]
MISSING = "—"
DECIMALS = 6

CELL = ("task", "method", "train_eta", "train_kappa", "attack", "eta", "kappa", "mass_scale", "damping_scale")
_BUDGETS = ("train_eta", "train_kappa", "eta", "kappa")


def label(method: str) -> str:
    """The paper's name of a method (METHODS[m].label), or the name itself if unknown."""
    return METHODS[method].label if method in METHODS else str(method)


def rnd(x) -> float:
    return round(float(x), DECIMALS) + 0.0


def resolve_table_budget(table_budget: Mapping[str, float] | None) -> dict[str, float]:
    out = dict(DEFAULT_TABLE_BUDGET)
    out.update({k: float(v) for k, v in (table_budget or {}).items()})
    return out


def inferred_table_budget(runs: pd.DataFrame, tasks, given: Mapping[str, float] | None) -> dict[str, float]:
    """Table budgets of the tasks that neither --suite nor the paper names, read off their runs:
    the one positive budget every robust protagonist of the task was trained at. A task whose
    protagonists were trained at several budgets (or none) keeps FALLBACK_BUDGET."""
    known = set(DEFAULT_TABLE_BUDGET) | set(given or {})
    if runs.empty:
        return {}
    train = runs[runs["kind"] == "train"]
    out = {}
    for task in tasks:
        if task in known:
            continue
        mine = train[train["task"] == task]
        levels = {rnd(v) for col in ("eta", "kappa") for v in mine[col] if float(v) > 0}
        if len(levels) == 1:
            out[task] = levels.pop()
    return out


def budget_for(task: str, table_budget: Mapping[str, float]) -> float:
    return rnd(table_budget.get(task, FALLBACK_BUDGET))


def train_budget(method: str, tb: float) -> tuple[float, float]:
    """The (eta, kappa) a method is trained with "at the table budget" tb."""
    tb = rnd(tb)
    return {"ppo": (0.0, 0.0), "nr": (tb, 0.0), "atla": (0.0, tb)}.get(method, (tb, tb))


def attack_budget(attack: str, tb: float, train: tuple[float, float] = (0.0, 0.0)) -> tuple[float, float]:
    """The evaluation (eta, kappa) of an attack kind at the table budget, by what it perturbs.

    none -> (0, 0); action-only kinds -> (tb, 0); observation-only -> (0, tb); hybrids -> (tb, tb);
    co-trained -> the run's own training budget ``train``.
    """
    from asabench.attacks import ATTACKS

    tb = rnd(tb)
    if attack == "co-trained":
        return rnd(train[0]), rnd(train[1])
    target = ATTACKS[attack].target if attack in ATTACKS else "hybrid"
    return {"none": (0.0, 0.0), "action": (tb, 0.0), "obs": (0.0, tb)}.get(target, (tb, tb))


def order_tasks(tasks: Iterable[str]) -> list[str]:
    """Paper order first (PendulumSwingup, FingerSpin, CheetahRun), then the rest alphabetically."""
    tasks = {str(t) for t in tasks if isinstance(t, str) and t}
    return [t for t in PAPER_TASKS if t in tasks] + sorted(tasks - set(PAPER_TASKS))


def order_methods(methods: Iterable[str]) -> list[str]:
    ms = {str(m) for m in methods if isinstance(m, str)}
    return [m for m in METHOD_ORDER if m in ms] + sorted(ms - set(METHOD_ORDER))


def fmt_ms(mean, std, digits: int = 1) -> str:
    """"mean ± std" with the paper's one decimal, or "—" when missing."""
    if mean is None or std is None or not np.isfinite(mean):
        return MISSING
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def fmt_budget(eta: float, kappa: float) -> str:
    if eta == 0 and kappa == 0:
        return "no adversary"
    if eta == kappa:
        return f"η = κ = {eta:g}"
    if kappa == 0:
        return f"η = {eta:g}"
    if eta == 0:
        return f"κ = {kappa:g}"
    return f"η = {eta:g}, κ = {kappa:g}"


def max_return(runs: pd.DataFrame | None, task: str) -> float:
    """The largest possible episode return of `task`'s protagonists: DM Control rewards are in
    [0, 1] per control step, so it is the episode length in env steps (MAX_RETURN when unknown)."""
    import json

    if runs is None or runs.empty or "config_json" not in runs:
        return MAX_RETURN
    lengths = []
    for text in runs.loc[(runs["kind"] == "train") & (runs["task"] == task), "config_json"].dropna():
        try:
            lengths.append(float(json.loads(text)["episode_length"]))
        except (ValueError, KeyError, TypeError):
            continue
    return max(lengths) if lengths else MAX_RETURN


def unfinished_runs(runs: pd.DataFrame | None) -> set[str]:
    if runs is None or runs.empty:
        return set()
    return set(runs.loc[runs["status"] != "completed", "run_id"].astype(str))


# Segment starts come from the training host's clock, evaluation times from the evaluating host's:
# a row is taken for stale only when it predates the last start by more than clocks disagree by.
CLOCK_SLACK_S = 120.0


def last_training_start(segments: pd.DataFrame | None) -> dict[str, float]:
    """{run_id: when its latest stretch of training (claim) began}, from the registry's segments."""
    if segments is None or segments.empty:
        return {}
    return {str(k): float(v) for k, v in segments.groupby("run_id")["started"].max().items()}


def transfer_attacks(evals: pd.DataFrame, runs: pd.DataFrame | None) -> pd.Series:
    """Rows whose attacker is an attack run of the registry trained against another victim than
    the row's run. Rows without an attacker run (clean, random, white-box, co-trained) never are."""
    out = pd.Series(False, index=evals.index)
    if runs is None or runs.empty or evals.empty or not {"kind", "parent"} <= set(runs.columns):
        return out
    attackers = runs[runs["kind"] == "attack"].drop_duplicates("run_id").set_index("run_id")
    who = evals["attacker"].astype(str)
    known = who.isin(attackers.index.astype(str))
    if not known.any():
        return out
    attackers.index = attackers.index.astype(str)
    out[known] = who[known].map(attackers["parent"].astype(str)) != evals.loc[known, "run_id"].astype(str)
    return out


def protagonist_runs(runs: pd.DataFrame) -> pd.DataFrame:
    """The registry's protagonist ('train' kind) runs, one row per run id, their budgets rounded as
    cells round them and an absent one read as 0."""
    df = runs[runs["kind"] == "train"].drop_duplicates("run_id").copy()
    for col in ("eta", "kappa"):
        df[col] = df[col].fillna(0.0).astype(float).round(DECIMALS) + 0.0
    return df


def trained_seeds(runs: pd.DataFrame | None) -> dict[tuple, int]:
    """{(task, method, train eta, train kappa): protagonist runs the registry holds}, whatever
    their status: the seeds a cell of that protagonist should have. A seed that failed, diverged
    or was never evaluated is missing from the cell, and the median of the rest flatters it."""
    if runs is None or runs.empty or not {"kind", "task", "method", "eta", "kappa"} <= set(runs.columns):
        return {}
    sizes = protagonist_runs(runs).groupby(["task", "method", "eta", "kappa"]).size()
    return {(str(t), str(m), float(e), float(k)): int(n) for (t, m, e, k), n in sizes.items()}


def prepare_evaluations(evaluations: pd.DataFrame, runs: pd.DataFrame | None = None,
                        segments: pd.DataFrame | None = None) -> tuple[pd.DataFrame, dict]:
    """One row per cell and run (see the module docstring); returns (rows, counts of what was left out)."""
    df = evaluations.copy()
    notes = {"evaluations": int(len(df)), "incomplete_run": 0, "before_last_training": 0, "transfer_attacker": 0,
             "no_returns": 0, "duplicates": 0, "other_protocol": 0}
    if df.empty:
        return df, notes
    other = pd.Series(False, index=df.index)
    for col, default in (("threat", "multiplicative"), ("attacker_mode", "sample")):
        if col in df.columns:
            other |= df[col].fillna(default).astype(str) != default
    notes["other_protocol"] = int(other.sum())
    df = df[~other]
    for col in _BUDGETS:
        df[col] = df[col].fillna(0.0).astype(float).round(DECIMALS) + 0.0
    for col in ("mass_scale", "damping_scale"):
        df[col] = df[col].fillna(1.0).astype(float).round(DECIMALS) + 0.0
    bad = unfinished_runs(runs)
    drop = df["run_id"].astype(str).isin(bad) | df["attacker"].astype(str).isin(bad)
    notes["incomplete_run"] = int(drop.sum())
    df = df[~drop]
    started = last_training_start(segments)
    if started:
        created = df["created"].astype(float)
        stale = pd.Series(False, index=df.index)
        for col in ("run_id", "attacker"):
            stale |= created < df[col].astype(str).map(started).astype(float).fillna(-np.inf) - CLOCK_SLACK_S
        notes["before_last_training"] = int(stale.sum())
        df = df[~stale]
    transfer = transfer_attacks(df, runs)
    notes["transfer_attacker"] = int(transfer.sum())
    df = df[~transfer]
    ok = df["mean"].notna() & np.isfinite(df["mean"].astype(float))
    notes["no_returns"] = int((~ok).sum())
    df = df[ok].copy()
    df["seed"] = df["seed"].astype(int)
    df["_det"] = ~df["deterministic"].astype(bool)
    df["_mjx"] = df["backend"].astype(str) != "mjx"
    df["_eps"] = -df["episodes"].astype(int)
    df = df.sort_values(["_det", "_mjx", "_eps", "mean", "created"], ascending=[True, True, True, True, False])
    before = len(df)
    df = df.drop_duplicates(list(CELL) + ["run_id"], keep="first").drop(columns=["_det", "_mjx", "_eps"])
    notes["duplicates"] = before - len(df)
    return df.reset_index(drop=True), notes


def prepare_curves(curves: pd.DataFrame, runs: pd.DataFrame | None = None) -> pd.DataFrame:
    """Curve points of protagonist ('train' kind) runs, budgets rounded, sorted by step."""
    df = curves.copy()
    if df.empty:
        return df
    if runs is not None and not runs.empty:
        train_ids = set(runs.loc[runs["kind"] == "train", "run_id"].astype(str))
        df = df[df["run_id"].astype(str).isin(train_ids)]
    df = df[df["task"].notna() & df["method"].notna() & df["value"].notna()].copy()
    for col in ("eta", "kappa"):
        df[col] = df[col].fillna(0.0).astype(float).round(DECIMALS) + 0.0
    return df.sort_values(["run_id", "kind", "step"]).reset_index(drop=True)


class CellIndex:
    """Evaluation rows grouped by cell; ``get`` applies the median-seed protocol."""

    def __init__(self, rows: pd.DataFrame, notes: dict | None = None, trained: Mapping[tuple, int] | None = None):
        self.rows = rows
        self.notes = notes or {}
        self.trained = dict(trained or {})  # see trained_seeds; empty: every cell reads as complete
        self._groups: dict[tuple, pd.DataFrame] = {}
        if not rows.empty:
            for key, sub in rows.groupby(list(CELL), sort=False):
                self._groups[tuple(key)] = sub

    @classmethod
    def from_frames(cls, evaluations: pd.DataFrame, runs: pd.DataFrame | None = None,
                    segments: pd.DataFrame | None = None) -> "CellIndex":
        return cls(*prepare_evaluations(evaluations, runs, segments), trained=trained_seeds(runs))

    @staticmethod
    def key(task, method, train, attack, ev, mass=1.0, damping=1.0) -> tuple:
        return (task, method, rnd(train[0]), rnd(train[1]), attack, rnd(ev[0]), rnd(ev[1]), rnd(mass), rnd(damping))

    def group(self, *args, **kw) -> pd.DataFrame | None:
        return self._groups.get(self.key(*args, **kw))

    def seed_means(self, *args, **kw) -> dict[str, float]:
        """{run id: mean return} of one cell's seeds (empty if the cell has no rows)."""
        sub = self.group(*args, **kw)
        return {} if sub is None else {str(r): float(m) for r, m in zip(sub["run_id"], sub["mean"])}

    def trained_count(self, task, method, train) -> int:
        """How many protagonist runs of (task, method, training budget) the registry holds."""
        return self.trained.get(self.key(task, method, train, "none", (0.0, 0.0))[:4], 0)  # the key's first 4

    def get(self, *args, **kw) -> dict | None:
        """The cell's median-seed summary; None if no rows.

        mean, std, seed, episodes, run_id and code_version are the median seed's; n_seeds counts the
        cell's members and n_trained the protagonist runs of its config (at least n_seeds);
        episodes_min and episodes_max are the fewest and most episodes any member was scored on."""
        key = self.key(*args, **kw)
        sub = self._groups.get(key)
        if sub is None or sub.empty:
            return None
        # One member per run (two configs' runs may share a seed number), ordered by seed and run
        # id, so that median_seed's tie-break by the smaller key is the smaller seed.
        sub = sub.sort_values(["seed", "run_id"])
        by_member = {i: np.asarray(r, dtype=float) for i, r in enumerate(sub["returns"])}
        row = sub.iloc[median_seed(by_member)]
        version = row.get("code_version")
        return {"mean": float(row["mean"]), "std": float(row["std"]), "seed": int(row["seed"]),
                "n_seeds": int(len(sub)), "n_trained": max(int(len(sub)), self.trained.get(key[:4], 0)),
                "episodes": int(row["episodes"]), "episodes_min": int(sub["episodes"].astype(int).min()),
                "episodes_max": int(sub["episodes"].astype(int).max()),
                "run_id": str(row["run_id"]), "code_version": None if pd.isna(version) else str(version)}

    def values(self, column: str, **filters) -> list:
        """Sorted distinct values of ``column`` among rows matching ``filters`` (column=value)."""
        df = self.rows
        if df.empty:
            return []
        mask = np.ones(len(df), dtype=bool)
        for col, val in filters.items():
            mask &= (df[col] == (rnd(val) if isinstance(val, float) else val)).to_numpy()
        return sorted(df.loc[mask, column].dropna().unique().tolist())

    def summary_frame(self) -> pd.DataFrame:
        """Every cell's median-seed summary (the numbers all tables and figures are built from)."""
        out = []
        for key in self._groups:
            s = self.get(*key[:2], key[2:4], key[4], key[5:7], key[7], key[8])
            out.append({**dict(zip(CELL, key)), **s})
        cols = list(CELL) + ["n_seeds", "n_trained", "seed", "episodes", "episodes_min", "episodes_max", "mean",
                             "std", "run_id", "code_version"]
        df = pd.DataFrame(out, columns=cols)
        return df.sort_values(list(CELL)).reset_index(drop=True) if not df.empty else df


def as_cells(evaluations, runs: pd.DataFrame | None = None) -> CellIndex:
    return evaluations if isinstance(evaluations, CellIndex) else CellIndex.from_frames(evaluations, runs)
