"""Training stability, beyond the paper: how each seed's clean training-time evaluation ended.

The paper's tables report the median seed, which hides whether the other seeds learned. Here,
per (task, method, training budget), from the 'eval' curve of every protagonist (clean
deterministic evaluation during training):

* final: the last evaluation's return; peak: the best evaluation's return;
* not learned: seeds whose peak stayed below half of the best peak that any seed of any method
  reached on the task (so the bar rises with what the task allows, not a fixed number);
* dropped: seeds that learned but ended below half of their own peak (a collapse not recovered
  from by the end of training);
* unfinished: seeds whose run is not completed (paused or failed), whose final is not final.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from asabench.report.common import MISSING, fmt_budget, label, order_methods, order_tasks, prepare_curves, unfinished_runs
from asabench.stats import iqm

LEARNED_SHARE = 0.5  # of the task's best peak
DROP_SHARE = 0.5  # of the seed's own peak
COLUMNS = ["task", "method", "eta", "kappa", "n_seeds", "iqm_final", "median_final", "finals", "peaks",
           "n_not_learned", "n_dropped", "n_unfinished"]


def per_seed(curves: pd.DataFrame, runs: pd.DataFrame | None = None) -> pd.DataFrame:
    """One row per protagonist run with an 'eval' curve: task, method, eta, kappa, seed, run_id,
    final, peak, last_step, learned, dropped, unfinished."""
    df = prepare_curves(curves, runs)
    cols = ["task", "method", "eta", "kappa", "seed", "run_id", "final", "peak", "last_step", "learned", "dropped",
            "unfinished"]
    if df.empty or not (df["kind"] == "eval").any():
        return pd.DataFrame(columns=cols)
    df = df[df["kind"] == "eval"]
    open_ = unfinished_runs(runs)
    rows = []
    for run_id, g in df.groupby("run_id", sort=False):
        g = g.sort_values("step")
        first = g.iloc[0]
        rows.append({"task": first["task"], "method": first["method"], "eta": first["eta"], "kappa": first["kappa"],
                     "seed": int(first["seed"]) if pd.notna(first["seed"]) else -1, "run_id": str(run_id),
                     "final": float(g["value"].iloc[-1]), "peak": float(g["value"].max()),
                     "last_step": int(g["step"].iloc[-1]), "unfinished": str(run_id) in open_})
    out = pd.DataFrame(rows)
    best = out.groupby("task")["peak"].transform("max")
    out["learned"] = out["peak"] >= LEARNED_SHARE * best
    out["dropped"] = out["learned"] & (out["final"] < DROP_SHARE * out["peak"])
    return out[cols]


def stability_frame(curves: pd.DataFrame, runs: pd.DataFrame | None = None) -> pd.DataFrame:
    """Per (task, method, eta, kappa): seeds, IQM and median of finals, per-seed finals and peaks
    (seed order), and the counts of seeds not learned, dropped and unfinished."""
    seeds = per_seed(curves, runs)
    if seeds.empty:
        return pd.DataFrame(columns=COLUMNS)
    rows = []
    for (task, method, eta, kappa), g in seeds.groupby(["task", "method", "eta", "kappa"], sort=False):
        g = g.sort_values("seed")
        finals = g["final"].to_numpy(float)
        rows.append({"task": task, "method": method, "eta": eta, "kappa": kappa, "n_seeds": len(g),
                     "iqm_final": float(iqm(finals)), "median_final": float(np.median(finals)),
                     "finals": [float(x) for x in finals], "peaks": [float(x) for x in g["peak"]],
                     "n_not_learned": int((~g["learned"]).sum()), "n_dropped": int(g["dropped"].sum()),
                     "n_unfinished": int(g["unfinished"].sum())})
    out = pd.DataFrame(rows, columns=COLUMNS)
    t_order = {t: i for i, t in enumerate(order_tasks(out["task"]))}
    m_order = {m: i for i, m in enumerate(order_methods(out["method"]))}
    key = out.apply(lambda r: (t_order[r["task"]], m_order[r["method"]], max(r["eta"], r["kappa"]), r["eta"]), axis=1)
    return out.iloc[sorted(range(len(out)), key=lambda i: key.iloc[i])].reset_index(drop=True)


def stability_display(frame: pd.DataFrame) -> pd.DataFrame:
    if frame.empty:
        return pd.DataFrame({"result": [MISSING]})
    rows = []
    for r in frame.itertuples(index=False):
        rows.append({"Task": r.task, "Method": label(r.method), "budget": fmt_budget(r.eta, r.kappa),
                     "seeds": r.n_seeds, "final: IQM": f"{r.iqm_final:.0f}",
                     "final (peak) per seed": ", ".join(f"{f:.0f} ({p:.0f})" for f, p in zip(r.finals, r.peaks)),
                     "not learned": r.n_not_learned, "dropped": r.n_dropped,
                     "unfinished": r.n_unfinished})
    return pd.DataFrame(rows)
