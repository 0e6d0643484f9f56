"""The report's provenance section: what the numbers were computed from, and when."""

from __future__ import annotations

import datetime as _dt
import platform
import re
from importlib import metadata
from pathlib import Path

import pandas as pd

from asabench.report.common import label, protagonist_runs
from asabench.report.render import Doc


def _versions() -> str:
    out = [f"python {platform.python_version()}"]
    for name in ("asabench", "numpy", "pandas", "matplotlib"):
        try:
            out.append(f"{name} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            pass
    return ", ".join(out)


def _report_code_version() -> str:
    try:
        from asabench.provenance import code_version

        return code_version()
    except Exception:  # noqa: BLE001 - provenance must never break the report
        return "unknown"


def _count_by(frames: dict[str, pd.DataFrame], column: str) -> pd.DataFrame:
    parts = []
    for name, df in frames.items():
        if not df.empty and column in df:
            parts.append(df[column].fillna("(none)").astype(str).value_counts().rename(name))
    if not parts:
        return pd.DataFrame(columns=[column] + list(frames))
    out = pd.concat(parts, axis=1).fillna(0).astype(int)
    return out.rename_axis(column).reset_index()


def trained_under(runs: pd.DataFrame, segments: pd.DataFrame | None) -> pd.DataFrame:
    """One row per (run, code version, device) that trained part of it.

    A run resumed on another card or at another commit appears once per combination; runs
    without recorded segments (registries older than schema 2) keep their runs-table values.
    """
    cols = ["run_id", "code_version", "device"]
    if runs.empty:
        return pd.DataFrame(columns=cols)
    seg = segments[cols] if segments is not None and not segments.empty else pd.DataFrame(columns=cols)
    seg = seg[seg["run_id"].isin(runs["run_id"])]
    rest = runs.loc[~runs["run_id"].isin(seg["run_id"]), cols]
    both = pd.concat([seg, rest], ignore_index=True)
    return both.fillna({"code_version": "(none)", "device": "(none)"}).drop_duplicates(ignore_index=True)


def mixed_runs(runs: pd.DataFrame, segments: pd.DataFrame | None) -> pd.DataFrame:
    """The runs trained under more than one code version or device, with their segments in order."""
    cols = ["run_id", "from_step", "code_version", "device"]
    if segments is None or segments.empty or runs.empty:
        return pd.DataFrame(columns=cols)
    seg = segments[segments["run_id"].isin(runs["run_id"])]
    n = seg.groupby("run_id")[["code_version", "device"]].nunique(dropna=False).max(axis=1)
    keep = seg[seg["run_id"].isin(n[n > 1].index)]
    # Consecutive claims by the same version and device are one stretch of training (None and
    # None are the same here, which a plain != would deny).
    key = keep[["run_id", "code_version", "device"]].fillna("(none)")
    keep = keep[(key.shift() != key).any(axis=1)]
    return keep[cols].reset_index(drop=True)


def _attacker_label(method: str) -> str:
    """An attacker row by its attack's name ('hybrid attacker'), not its architecture's method ('asa')."""
    from asabench.attacks import ATTACKS

    kinds = [a.name for a in ATTACKS.values() if a.family == "learned" and a.method == method]
    return f"{kinds[0]} attacker" if kinds else str(method)


def _seed_groups(run_ids, segments: pd.DataFrame | None) -> str:
    """The seed groups (seeds trained in one program) of these runs' stretches: '0,1,2', '0,1 | 2',
    or 'not recorded' (registries before schema 4, claims that never trained)."""
    if segments is None or segments.empty or "seeds" not in segments.columns:
        return "not recorded"
    run_ids = set(run_ids)
    recorded = segments[segments["run_id"].isin(run_ids) & segments["seeds"].notna()]
    groups = sorted(set(recorded["seeds"]), key=lambda g: [int(x) for x in g.split(",")])
    unrecorded = len(run_ids - set(recorded["run_id"]))
    if groups and unrecorded:
        groups.append(f"not recorded for {unrecorded} run(s)")
    return " | ".join(groups) if groups else "not recorded"


def config_table(runs: pd.DataFrame, segments: pd.DataFrame | None = None) -> pd.DataFrame:
    """One row per (kind, task, method, budget, config hash): seeds, the seed groups they trained
    in (a seed's numbers repeat bit for bit only in its group), timesteps, statuses."""
    cols = ["kind", "task", "method", "eta", "kappa", "config_hash", "runs", "seeds", "seed_groups", "num_timesteps",
            "status"]
    if runs.empty:
        return pd.DataFrame(columns=cols)
    df = runs.copy()
    df[["eta", "kappa"]] = df[["eta", "kappa"]].fillna(0.0).round(6)
    rows = []
    for key, g in df.groupby(["kind", "task", "method", "eta", "kappa", "config_hash"], dropna=False, sort=True):
        kind, task, method, eta, kappa, chash = key
        statuses = g["status"].value_counts()
        rows.append({"kind": kind, "task": task, "method": label(method) if kind == "train" else _attacker_label(method),
                     "eta": f"{eta:g}", "kappa": f"{kappa:g}", "config_hash": chash, "runs": len(g),
                     "seeds": ",".join(str(int(s)) for s in sorted(g["seed"].dropna().unique())),
                     "seed_groups": _seed_groups(g.get("run_id", ()), segments),
                     "num_timesteps": ",".join(str(int(t)) for t in sorted(g["num_timesteps"].dropna().unique())),
                     "status": ", ".join(f"{k} {v}" for k, v in statuses.items())})
    return pd.DataFrame(rows, columns=cols)


def mixed_configs(runs: pd.DataFrame) -> pd.DataFrame:
    """Protagonist cells (task, method, budget) whose runs were trained under more than one config:
    the report pools them, since a cell, a curve panel and a stability row are keyed by task,
    method and budget. Runs of every status count: Figures 3 and 7 draw paused runs too."""
    cols = ["task", "method", "eta", "kappa", "configs", "config_hashes", "runs"]
    need = {"kind", "config_hash", "task", "method", "eta", "kappa"}
    if runs.empty or not need <= set(runs.columns):
        return pd.DataFrame(columns=cols)
    df = protagonist_runs(runs)
    rows = []
    for (task, method, eta, kappa), g in df.groupby(["task", "method", "eta", "kappa"], sort=True):
        hashes = sorted(g["config_hash"].fillna("(none)").astype(str).unique())
        if len(hashes) > 1:
            rows.append({"task": task, "method": method, "eta": eta, "kappa": kappa, "configs": len(hashes),
                         "config_hashes": ", ".join(hashes), "runs": len(g)})
    return pd.DataFrame(rows, columns=cols)


def mixed_configs_warning(mixed: pd.DataFrame) -> str | None:
    """One paragraph for the top of the index, or None when every cell has one config."""
    if mixed.empty:
        return None
    named = "; ".join(f"{r.task} {label(r.method)} at ({r.eta:g}, {r.kappa:g}): {r.configs} configs"
                      for r in mixed.head(4).itertuples())
    more = f"; and {len(mixed) - 4} more" if len(mixed) > 4 else ""
    return (f"Warning: {len(mixed)} protagonist cell(s) pool runs trained under different configurations "
            f"({named}{more}). A cell is keyed by task, method and budget, so their seeds are pooled as if "
            "they were replicas. Keep runs of different configs in separate results folders; configs.csv "
            "lists every config hash.")


def uneven_cells_warning(summary: pd.DataFrame) -> str | None:
    """One paragraph for the top of the index, or None when every cell holds every trained seed
    and its seeds were scored on equally many episodes. `summary`: CellIndex.summary_frame()."""
    if summary.empty or not {"n_trained", "episodes_min", "episodes_max"} <= set(summary.columns):
        return None
    short = summary[summary["n_trained"] > summary["n_seeds"]]
    uneven = summary[summary["episodes_min"] < summary["episodes_max"]]
    parts = []
    if not short.empty:
        named = "; ".join(f"{r.task} {label(r.method)} trained at ({r.train_eta:g}, {r.train_kappa:g}) under "
                          f"{r.attack} ({r.eta:g}, {r.kappa:g}): {int(r.n_seeds)} of {int(r.n_trained)}"
                          for r in short.head(3).itertuples())
        more = f"; and {len(short) - 3} more" if len(short) > 3 else ""
        parts.append(f"{len(short)} cell(s) hold fewer seeds than were trained ({named}{more}): a seed that failed "
                     "or was not evaluated is left out, and the median of the others may flatter the method.")
    if not uneven.empty:
        parts.append(f"{len(uneven)} cell(s) score their seeds on different numbers of episodes, so their "
                     "seeds' means are not equally precise.")
    if not parts:
        return None
    return ("Warning: " + " ".join(parts) + " cells.csv has n_seeds, n_trained, episodes_min and "
            "episodes_max for every cell.")


def _diverged_column(evals: pd.DataFrame) -> pd.Series:
    """Each row's count of diverged episodes; NaN where it was not counted (before schema 3)."""
    if "diverged" not in evals.columns:
        return pd.Series(float("nan"), index=evals.index)
    return pd.to_numeric(evals["diverged"], errors="coerce")


def diverged_evaluations(evals: pd.DataFrame) -> pd.DataFrame:
    """Evaluation rows with episodes whose simulation diverged (their returns stop there). The
    report passes the rows its cells are made of: a superseded row's episodes are in no number."""
    cols = ["task", "method", "run_id", "attack", "eta", "kappa", "mass_scale", "damping_scale", "diverged", "episodes"]
    if evals.empty or "diverged" not in evals.columns:
        return pd.DataFrame(columns=cols)
    return evals.loc[_diverged_column(evals).fillna(0) > 0, cols].reset_index(drop=True)


def diverged_warning(diverged: pd.DataFrame) -> str | None:
    """One paragraph for the top of the index, or None when no episode the report reads diverged."""
    if diverged.empty:
        return None
    named = "; ".join(f"{r.task} {label(r.method)} under {r.attack} ({r.eta:g}, {r.kappa:g})"
                      + ("" if (r.mass_scale, r.damping_scale) == (1, 1) else f" mass {r.mass_scale:g} damping {r.damping_scale:g}")
                      + f": {int(r.diverged)} of {int(r.episodes)}" for r in diverged.head(4).itertuples())
    more = f"; and {len(diverged) - 4} more" if len(diverged) > 4 else ""
    return (f"Warning: {int(diverged['diverged'].sum())} evaluation episode(s) in {len(diverged)} row(s) ended in a "
            f"diverged simulation ({named}{more}). Their returns count only the steps before the divergence, "
            "so those cells understate what the policy would have earned in a stable simulator; "
            "diverged.csv lists every such row.")


def _divergence_counts(evals: pd.DataFrame) -> dict:
    """Diverged episodes over the rows that counted them, and how many rows (stored before schema
    3) did not: 0 diverged of uncounted rows is not a clean bill."""
    d = _diverged_column(evals)
    return {"diverged_episodes": int(d.fillna(0).sum()), "evaluations_divergence_not_counted": int(d.isna().sum())}


def provenance(runs: pd.DataFrame, curves: pd.DataFrame, evals: pd.DataFrame, notes: dict,
               registry_path: Path | str, segments: pd.DataFrame | None = None,
               read: pd.DataFrame | None = None) -> dict:
    """Plain facts for manifest.json; `read`: the evaluation rows the report's cells are made of
    (the divergence counts are theirs; all of `evals` if not given)."""
    trained = trained_under(runs, segments)
    return {
        "generated": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "registry": str(registry_path),
        "report_code_version": _report_code_version(),
        "software": _versions(),
        "runs": int(len(runs)),
        "train_runs": int((runs["kind"] == "train").sum()) if not runs.empty else 0,
        "attack_runs": int((runs["kind"] == "attack").sum()) if not runs.empty else 0,
        "curve_points": int(len(curves)),
        "evaluations": int(len(evals)),
        **_divergence_counts(evals if read is None else read),
        "evaluations_left_out": {k: int(v) for k, v in notes.items() if k != "evaluations"},
        "code_versions": sorted({str(v) for df in (trained, evals) if not df.empty
                                 for v in df["code_version"].dropna() if v != "(none)"}),
        "devices": sorted({str(v) for df in (trained, evals) if not df.empty
                           for v in df["device"].dropna() if v != "(none)"}),
        "runs_with_mixed_provenance": int(mixed_runs(runs, segments)["run_id"].nunique()),
        "config_hashes": int(runs["config_hash"].nunique()) if not runs.empty else 0,
        "cells_with_mixed_configs": int(len(mixed_configs(runs))),
    }


def suite_label(suite_name) -> str:
    """A suite as the report names it: 'quick', also when given as suites/quick.toml."""
    return Path(str(suite_name)).stem if str(suite_name).endswith(".toml") else str(suite_name)


def figure_stamp(prov: dict, suite_name: str | None = None) -> str:
    """One line for under every figure: the suite, the cards and code versions its runs and
    evaluations were produced with, and when the report was made (the index's Provenance has all)."""
    def listed(values, short=None, most=3):  # a long list would widen the PNG to fit it
        values = list(dict.fromkeys(short(v) if short else v for v in values))
        if not values:
            return "none recorded"
        more = f" +{len(values) - most} more" if len(values) > most else ""
        return ", ".join(values[:most]) + more

    def card(device: str) -> str:  # "gpu:NVIDIA H200 x1" -> "NVIDIA H200"
        return device.split(":", 1)[-1].rsplit(" x", 1)[0]

    def short(version: str) -> str:  # a commit hash as git log --oneline prints it, keeping "-dirty"
        m = re.fullmatch(r"([0-9a-f]{7,40})(-dirty)?", str(version))
        return m.group(1)[:7] + (m.group(2) or "") if m else str(version)

    parts = [f"suite {suite_label(suite_name)}" if suite_name else None,
             f"on {listed(prov['devices'], card)}",
             f"code {listed(prov['code_versions'], short)}",
             f"report {prov['generated'][:10]} (code {short(prov['report_code_version'])})"]
    return "asabench · " + " · ".join(p for p in parts if p)


def add_provenance(doc: Doc, prov: dict, runs: pd.DataFrame, evals: pd.DataFrame, config_csv: str | None,
                   segments: pd.DataFrame | None = None) -> None:
    left = prov["evaluations_left_out"]
    doc.h(2, "Provenance", "provenance")
    doc.items([
        f"Generated {prov['generated']} from registry `{prov['registry']}`.",
        f"Report code version `{prov['report_code_version']}`; {prov['software']}.",
        f"{prov['runs']} runs ({prov['train_runs']} protagonist, {prov['attack_runs']} attacker), "
        f"{prov['curve_points']} curve points, {prov['evaluations']} evaluation rows.",
        f"Evaluation rows left out: {left.get('incomplete_run', 0)} of runs or attackers not completed, "
        f"{left.get('before_last_training', 0)} made before their run or attacker trained further, "
        f"{left.get('transfer_attacker', 0)} with an attacker trained against another victim, "
        f"{left.get('no_returns', 0)} without returns, {left.get('duplicates', 0)} superseded by another row "
        "of the same cell and run (selection rule above).",
        f"Diverged simulations: {prov['diverged_episodes']} episode(s) in the evaluation rows the report reads"
        + (f"; {prov['evaluations_divergence_not_counted']} of those rows were stored before asabench counted "
           "them (registry schema 3), so for them it is not known."
           if prov["evaluations_divergence_not_counted"] else "."),
        f"{prov['config_hashes']} distinct config hashes"
        + (f" (all listed in [{config_csv}]({config_csv}))." if config_csv else "."),
    ])
    trained = trained_under(runs, segments)
    for col, caption in (("code_version", "Code versions (number of runs that trained under each, a resumed run "
                                          "counted under every version it ran under; evaluation rows)."),
                         ("device", "Devices (number of runs that trained on each, a resumed run counted under "
                                    "every device it ran on; evaluation rows).")):
        # one row per run and value: a run resumed on two cards under one version counts once for it
        frames = {"runs": trained.drop_duplicates(["run_id", col]), "evaluations": evals}
        doc.table(_count_by(frames, col), caption)
    mixed = mixed_runs(runs, segments)
    if not mixed.empty:
        doc.table(mixed, f"The {mixed['run_id'].nunique()} runs trained under more than one code version or device: "
                         "each stretch from the step it resumed at (from_step, as the registry recorded it).")
    if not runs.empty:
        status = runs.groupby(["kind", "status"]).size().rename("runs").reset_index()
        doc.table(status, "Runs by kind and status.")
        table = config_table(runs[runs["kind"] == "train"], segments)
        doc.table(table, "Protagonist configurations: one row per cell and config hash (runs differing only by "
                         "seed share a hash).")
