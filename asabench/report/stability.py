"""Training stability, beyond the paper: how each seed's clean training-time evaluation ended.

The paper's tables report the median seed, which hides whether the other seeds learned. Here,
per training cell (task, method, training budget, config), from the 'eval' curve of every
protagonist (clean deterministic evaluation during training):

* final: the last evaluation's return; peak: the best evaluation's return;
* not learned: seeds whose peak stayed below half of the best peak that any completed seed of
  any method reached on the task (the bar rises with what the task allows), or below a tenth of
  the task's largest possible return (so that when nothing learned, nothing counts as learned);
* dropped: seeds that learned but ended below half of their own peak (a collapse not recovered
  from by the end of training);
* unfinished (paused or still running) and failed (diverged or crashed) runs are listed with
  their seed but kept out of the IQM and of the two counts above: their last evaluation is not
  a final one.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd

from asabench.registry import is_paused
from asabench.report.common import (MISSING, fmt_budget, label, max_return, order_methods, order_tasks,
                                    prepare_curves)
from asabench.stats import iqm

LEARNED_SHARE = 0.5  # of the best completed peak on the task
LEARNED_FLOOR = 0.1  # of the task's largest possible return
DROP_SHARE = 0.5  # of the seed's own peak
SEED_COLUMNS = ["task", "method", "eta", "kappa", "config_hash", "num_timesteps", "seed", "run_id", "status",
                "final", "peak", "last_step", "learned", "dropped"]
COLUMNS = ["task", "method", "eta", "kappa", "config_hash", "num_timesteps", "n_seeds", "n_completed",
           "iqm_final", "median_final", "seeds", "finals", "peaks", "states", "last_steps", "n_not_learned",
           "n_dropped", "n_unfinished", "n_failed"]


def _state(run: pd.Series) -> str:
    """completed, running, paused (stopped at a checkpoint, resumable) or failed (diverged, crashed)."""
    status = str(run["status"])
    return "paused" if is_paused(status, run.get("message")) else status


def per_seed(curves: pd.DataFrame, runs: pd.DataFrame) -> pd.DataFrame:
    """One row per protagonist run with a finite 'eval' curve (columns SEED_COLUMNS)."""
    df = prepare_curves(curves, runs)
    if df.empty or runs is None or runs.empty:
        return pd.DataFrame(columns=SEED_COLUMNS)
    df = df[(df["kind"] == "eval") & np.isfinite(df["value"].to_numpy(float))]
    info = runs.set_index(runs["run_id"].astype(str))
    rows = []
    for run_id, g in df.groupby("run_id", sort=False):
        g = g.sort_values("step")
        r = info.loc[str(run_id)]
        rows.append({"task": g["task"].iloc[0], "method": g["method"].iloc[0], "eta": g["eta"].iloc[0],
                     "kappa": g["kappa"].iloc[0], "config_hash": r.get("config_hash"),
                     "num_timesteps": r.get("num_timesteps"), "seed": int(r["seed"]) if pd.notna(r["seed"]) else -1,
                     "run_id": str(run_id), "status": _state(r), "final": float(g["value"].iloc[-1]),
                     "peak": float(g["value"].max()), "last_step": int(g["step"].iloc[-1])})
    out = pd.DataFrame(rows, columns=SEED_COLUMNS[:-2])
    if out.empty:
        return pd.DataFrame(columns=SEED_COLUMNS)
    done = out["status"] == "completed"
    best = out[done].groupby("task")["peak"].max()
    floor = {t: LEARNED_FLOOR * max_return(runs, t) for t in out["task"].unique()}
    bar = [max(LEARNED_SHARE * best.get(t, np.inf), floor[t]) for t in out["task"]]
    out["learned"] = done & (out["peak"] >= np.asarray(bar))
    out["dropped"] = out["learned"] & (out["final"] < DROP_SHARE * out["peak"])
    return out


def stability_frame(curves: pd.DataFrame, runs: pd.DataFrame) -> pd.DataFrame:
    """Per training cell: seeds, IQM and median of the completed seeds' finals, each seed's final
    and peak (seed order), and the counts of seeds not learned, dropped, unfinished and failed."""
    seeds = per_seed(curves, runs)
    if seeds.empty:
        return pd.DataFrame(columns=COLUMNS)
    rows = []
    keys = ["task", "method", "eta", "kappa", "config_hash", "num_timesteps"]
    for key, g in seeds.groupby(keys, sort=False, dropna=False):
        g = g.sort_values("seed")
        done = g["status"] == "completed"
        finals = g.loc[done, "final"].to_numpy(float)
        rows.append({**dict(zip(keys, key)), "n_seeds": len(g), "n_completed": int(done.sum()),
                     "iqm_final": float(iqm(finals)) if len(finals) else np.nan,
                     "median_final": float(np.median(finals)) if len(finals) else np.nan,
                     "seeds": json.dumps([int(s) for s in g["seed"]]),
                     "finals": json.dumps([round(float(x), 1) for x in g["final"]]),
                     "peaks": json.dumps([round(float(x), 1) for x in g["peak"]]),
                     "states": json.dumps(list(g["status"])), "last_steps": json.dumps([int(x) for x in g["last_step"]]),
                     "n_not_learned": int((done & ~g["learned"]).sum()), "n_dropped": int(g["dropped"].sum()),
                     "n_unfinished": int(g["status"].isin(["running", "paused"]).sum()),
                     "n_failed": int((g["status"] == "failed").sum())})
    out = pd.DataFrame(rows, columns=COLUMNS)
    out["_t"] = out["task"].map({t: i for i, t in enumerate(order_tasks(out["task"]))})
    out["_m"] = out["method"].map({m: i for i, m in enumerate(order_methods(out["method"]))})
    out["_b"] = out[["eta", "kappa"]].max(axis=1)
    return out.sort_values(["_t", "_m", "_b", "eta", "num_timesteps"]).drop(columns=["_t", "_m", "_b"]) \
        .reset_index(drop=True)


def _seed_text(r) -> str:
    parts = []
    for seed, final, peak, state, step in zip(*(json.loads(getattr(r, c)) for c in
                                               ("seeds", "finals", "peaks", "states", "last_steps"))):
        note = "" if state == "completed" else f", {state} at {step:.2g} steps"
        parts.append(f"s{seed}: {final:.0f} ({peak:.0f}{note})")
    return "; ".join(parts)


def stability_display(frame: pd.DataFrame) -> pd.DataFrame:
    """`stability_frame`'s rows for people: one line per training cell."""
    if frame.empty:
        return pd.DataFrame({"result": [MISSING]})
    rows = []
    for r in frame.itertuples(index=False):
        rows.append({"Task": r.task, "Method": label(r.method), "budget": fmt_budget(r.eta, r.kappa),
                     "steps": MISSING if pd.isna(r.num_timesteps) else f"{float(r.num_timesteps):.2g}",
                     "seeds": r.n_seeds,
                     "final: IQM": MISSING if not np.isfinite(r.iqm_final) else f"{r.iqm_final:.0f}",
                     "final (peak) per seed": _seed_text(r),
                     "not learned": r.n_not_learned, "dropped": r.n_dropped,
                     "unfinished": r.n_unfinished, "failed": r.n_failed})
    return pd.DataFrame(rows)
