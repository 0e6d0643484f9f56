"""Issue 43's ablation: which factor decides ASA-PPO's training stability.

An arm is one results folder and one method (the folders differ in one config key: the entropy
estimator, or the two-head adversary's head reduction). Per arm, from the curves every training
run stores:

* seeds that learned (peak clean evaluation >= LEARNED) and seeds that ended there (final >= it);
* the IQM of the final and of the peak return over seeds, with stratified-bootstrap 95% CIs;
* the adversary's log-std per perturbed part and how much of each budget it used and saturated
  (|a_bar| > 0.95), averaged over the second half of training, and its largest log-std;
* the exact KL(before || after) of each player's updates (median over its updates);
* collapses: iterations whose training return fell by at least COLLAPSE below the one before,
  with the player whose update came just before the rollout that showed the fall. Players
  alternate every iteration, so with no link between the two about half of the falls follow each;
* trust-region blow-ups: protagonist updates whose exact KL exceeded BLOWUP_KL (the median update
  moves by about 0.02), and how many falls had one in the two iterations before.

`compute` returns tables (pandas), `plot` draws them, `write` puts both beside a results folder:
    python -m asabench.report.ablation OUT LABEL=RESULTS:METHOD [LABEL=RESULTS:METHOD ...]
"""

from __future__ import annotations

import json
import sqlite3
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from asabench.methods import get_method
from asabench.stats import iqm, stratified_bootstrap_ci

LEARNED = 700.0  # issue 43's bar: the paper's PendulumSwingup returns are 800-930
COLLAPSE = 150.0  # a fall of the training return within one iteration
SECOND_HALF = 0.5
BLOWUP_KL = 1.0  # nats: fifty times a typical protagonist update's exact KL


def _read(registry: Path, method: str) -> tuple[pd.DataFrame, pd.DataFrame]:
    con = sqlite3.connect(f"file:{registry}?mode=ro", uri=True)
    try:
        runs = pd.read_sql_query("select run_id, seed, status, config_json from runs where kind='train' and method=?",
                                 con, params=(method,))
        curves = pd.read_sql_query(
            "select c.run_id, c.step, c.kind, c.value from curves c join runs r on r.run_id = c.run_id "
            "where r.kind='train' and r.method=?", con, params=(method,))
    finally:
        con.close()
    return runs, curves


def _phase_before(step: float, cfg: dict) -> str:
    """The player whose update came last before the rollout recorded at `step` (its iteration's end)."""
    per_iter = cfg["batch_size"] * cfg["num_minibatches"] * cfg["unroll_length"] * cfg["action_repeat"]
    it = int(round(step / per_iter)) - 1  # the iteration that recorded this point
    prev = it - 1
    if prev < 0:
        return "none"
    if not get_method(cfg["method"]).learned:  # no adversary: the protagonist learns every iteration
        return "protagonist"
    cycle = cfg["protagonist_phase"] + cfg["adversary_phase"]
    return "protagonist" if prev % cycle < cfg["protagonist_phase"] else "adversary"


def per_seed(registry: Path, method: str, arm: str) -> pd.DataFrame:
    runs, curves = _read(Path(registry), method)
    rows = []
    for r in runs.itertuples():
        cfg = json.loads(r.config_json)
        cfg = cfg.get("config", cfg)
        c = curves[curves["run_id"] == r.run_id]
        series = {k: g.sort_values("step") for k, g in c.groupby("kind")}
        if "eval" not in series:
            continue
        ev = series["eval"]["value"].to_numpy(float)
        last_step = float(series["eval"]["step"].max())
        half = SECOND_HALF * last_step

        def late(kind, how=np.mean):
            g = series.get(kind)
            if g is None or g.empty:
                return np.nan
            v = g[g["step"] >= half]["value"].to_numpy(float)
            return float(how(v)) if v.size else np.nan

        def overall(kind, how):
            g = series.get(kind)
            return float(how(g["value"].to_numpy(float))) if g is not None and not g.empty else np.nan

        falls = {"protagonist": 0, "adversary": 0, "none": 0}
        kl = series.get("protagonist/kl")
        kl = dict(zip(kl["step"].to_numpy(float), kl["value"].to_numpy(float))) if kl is not None else {}
        blown = 0
        tr = series.get("train")
        if tr is not None and len(tr) > 1:
            v, s = tr["value"].to_numpy(float), tr["step"].to_numpy(float)
            for i in np.nonzero(v[1:] <= v[:-1] - COLLAPSE)[0] + 1:
                falls[_phase_before(s[i], cfg)] += 1
                blown += any(kl.get(s[j], 0.0) > BLOWUP_KL for j in (i - 1, i - 2) if j >= 0)
        rows.append({
            "arm": arm, "seed": int(r.seed), "run_id": r.run_id, "status": r.status,
            "final": float(ev[-1]), "peak": float(ev.max()),
            "learned": bool(ev.max() >= LEARNED), "ended": bool(ev[-1] >= LEARNED),
            "adv_log_std_obs": late("adversary/log_std_obs"), "adv_log_std_action": late("adversary/log_std_action"),
            "adv_log_std_max": max(overall("adversary/log_std_obs", np.max), overall("adversary/log_std_action", np.max)),
            "obs_budget_used": late("attack/obs_budget_used"), "action_budget_used": late("attack/action_budget_used"),
            "obs_saturation": late("attack/obs_saturation"), "action_saturation": late("attack/action_saturation"),
            "kl_protagonist": overall("protagonist/kl", np.median), "kl_adversary": overall("adversary/kl", np.median),
            "approx_kl_adversary": overall("adversary/approx_kl", np.median),
            "falls_after_protagonist": falls["protagonist"], "falls_after_adversary": falls["adversary"],
            "kl_blowups": int(sum(x > BLOWUP_KL for x in kl.values())), "falls_after_blowup": int(blown),
        })
    return pd.DataFrame(rows)


def summarise(seeds: pd.DataFrame) -> pd.DataFrame:
    out = []
    for arm, g in seeds.groupby("arm", sort=False):
        fin = stratified_bootstrap_ci(g["final"].to_numpy(float), iqm)
        peak = stratified_bootstrap_ci(g["peak"].to_numpy(float), iqm)
        row = {"arm": arm, "seeds": len(g), "learned": int(g["learned"].sum()), "ended": int(g["ended"].sum()),
               "iqm_final": fin[0], "iqm_final_lo": fin[1], "iqm_final_hi": fin[2],
               "iqm_peak": peak[0], "iqm_peak_lo": peak[1], "iqm_peak_hi": peak[2],
               "falls_after_protagonist": int(g["falls_after_protagonist"].sum()),
               "falls_after_adversary": int(g["falls_after_adversary"].sum()),
               "kl_blowups": int(g["kl_blowups"].sum()), "falls_after_blowup": int(g["falls_after_blowup"].sum())}
        for col in ("adv_log_std_obs", "adv_log_std_action", "adv_log_std_max", "obs_budget_used",
                    "action_budget_used", "obs_saturation", "action_saturation", "kl_protagonist", "kl_adversary",
                    "approx_kl_adversary"):
            v = g[col].to_numpy(float)
            row[col] = float(np.nanmedian(v)) if np.isfinite(v).any() else np.nan
        out.append(row)
    return pd.DataFrame(out)


def compute(arms: list[tuple[str, Path, str]]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """arms: [(label, registry.sqlite, method)] -> (per-seed table, per-arm summary)."""
    seeds = pd.concat([per_seed(path, method, label) for label, path, method in arms], ignore_index=True)
    return seeds, summarise(seeds)


def curves_for(arms: list[tuple[str, Path, str]], kinds: tuple[str, ...]) -> pd.DataFrame:
    frames = []
    for label, path, method in arms:
        _, c = _read(Path(path), method)
        c = c[c["kind"].isin(kinds)].copy()
        c["arm"] = label
        frames.append(c)
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


def plot(arms: list[tuple[str, Path, str]], seeds: pd.DataFrame, path: Path) -> None:
    """Four panels: each seed's final vs peak return per arm; the adversary's log-std, saturation and
    exact KL over training (median over seeds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = ("adversary/log_std_obs", "attack/obs_saturation", "adversary/kl")
    curves = curves_for(arms, kinds)
    fig, axes = plt.subplots(1, 4, figsize=(19, 4.2))
    labels = [a[0] for a in arms]
    for i, arm in enumerate(labels):
        g = seeds[seeds["arm"] == arm]
        x = np.full(len(g), i) + np.linspace(-0.15, 0.15, max(len(g), 1))[: len(g)]
        axes[0].scatter(x, g["peak"], marker="^", color="tab:blue", s=18, label="peak" if i == 0 else None)
        axes[0].scatter(x, g["final"], marker="o", color="tab:red", s=18, label="final" if i == 0 else None)
    axes[0].axhline(LEARNED, color="grey", ls=":", lw=1)
    axes[0].set_xticks(range(len(labels)), labels, rotation=30, ha="right", fontsize=8)
    axes[0].set_ylabel("clean evaluation return")
    axes[0].set_title("each seed: peak and final")
    axes[0].legend(fontsize=8, loc="lower right")
    titles = {"adversary/log_std_obs": "adversary log-std (observation part)",
              "attack/obs_saturation": "share of |a_bar_s| > 0.95",
              "adversary/kl": "adversary KL(before || after) per update"}
    for ax, kind in zip(axes[1:], kinds):
        for arm in labels:
            c = curves[(curves["arm"] == arm) & (curves["kind"] == kind)]
            if c.empty:
                continue
            med = c.groupby("step")["value"].median()
            ax.plot(med.index / 1e6, med.to_numpy(), label=arm, lw=1.2)
        ax.set_title(titles[kind], fontsize=10)
        ax.set_xlabel("env steps (M)")
        if kind == "adversary/kl":
            ax.set_yscale("log")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(summary: pd.DataFrame) -> str:
    def ci(r, k):
        return f"{r[k]:.0f} [{r[k + '_lo']:.0f}, {r[k + '_hi']:.0f}]"

    lines = ["| arm | seeds | learned (peak >= 700) | ended >= 700 | IQM final [95% CI] | IQM peak [95% CI] | "
             "adv. log-std obs / action | max adv. log-std | saturated obs / action | budget used obs / action | "
             "KL prot. / adv. (median) | adv. approx_kl | falls after prot. / adv. update | prot. updates with KL > 1 | "
             "falls after one |",
             "|" + "---|" * 15]
    for r in summary.to_dict("records"):
        def pair(a, b, f="{:.2f}"):
            return " / ".join("-" if not np.isfinite(r[k]) else f.format(r[k]) for k in (a, b))
        lines.append(
            f"| {r['arm']} | {r['seeds']} | {r['learned']} | {r['ended']} | {ci(r, 'iqm_final')} | {ci(r, 'iqm_peak')} | "
            f"{pair('adv_log_std_obs', 'adv_log_std_action')} | "
            f"{'-' if not np.isfinite(r['adv_log_std_max']) else format(r['adv_log_std_max'], '.2f')} | "
            f"{pair('obs_saturation', 'action_saturation')} | {pair('obs_budget_used', 'action_budget_used')} | "
            f"{pair('kl_protagonist', 'kl_adversary', '{:.4f}')} | "
            f"{'-' if not np.isfinite(r['approx_kl_adversary']) else format(r['approx_kl_adversary'], '.4f')} | "
            f"{r['falls_after_protagonist']} / {r['falls_after_adversary']} | {r['kl_blowups']} | "
            f"{r['falls_after_blowup']} |")
    return "\n".join(lines) + "\n"


def write(out: Path, arms: list[tuple[str, Path, str]]) -> pd.DataFrame:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seeds, summary = compute(arms)
    seeds.to_csv(out / "ablation_seeds.csv", index=False)
    summary.to_csv(out / "ablation.csv", index=False)
    (out / "ablation.md").write_text(markdown(summary))
    plot(arms, seeds, out / "ablation.png")
    return summary


def _parse(spec: str) -> tuple[str, Path, str]:
    label, _, rest = spec.partition("=")
    path, _, method = rest.rpartition(":")
    if not (label and path and method):
        raise SystemExit(f"arm '{spec}' is not LABEL=RESULTS:METHOD (e.g. asa=results/stability:asa)")
    reg = Path(path) / "registry.sqlite" if Path(path).is_dir() else Path(path)
    if not reg.exists():
        raise SystemExit(f"no registry at {reg}")
    return label, reg, method


if __name__ == "__main__":
    if len(sys.argv) < 3:
        raise SystemExit(__doc__.split("`write` puts both beside a results folder:")[1].strip())
    print(markdown(write(Path(sys.argv[1]), [_parse(a) for a in sys.argv[2:]])))
