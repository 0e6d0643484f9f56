"""Issue 43's ablation table regenerates from the shipped registries, and its collapse count
attributes each fall to the player whose update came just before it."""

import sqlite3
from pathlib import Path

import numpy as np
import pandas as pd

from asabench.report import ablation

REF = Path(__file__).resolve().parents[1] / "results" / "reference" / "stability-h200"
ARMS = [("ppo (gaussian)", "gaussian", "ppo"), ("ppo (tanh)", "tanh", "ppo"), ("nhybrid (gaussian)", "gaussian", "nhybrid"),
        ("nhybrid (tanh)", "tanh", "nhybrid"), ("asa (gaussian, mean)", "gaussian", "asa"),
        ("asa (tanh, mean)", "tanh", "asa"), ("asa (gaussian, sum)", "sum", "asa")]


def test_the_shipped_ablation_table_regenerates_with_the_same_numbers():
    arms = [(label, REF / folder / "registry.sqlite", method) for label, folder, method in ARMS]
    seeds, summary = ablation.compute(arms)
    stored = pd.read_csv(REF / "ablation.csv")
    assert list(summary["arm"]) == list(stored["arm"])
    for col in ("seeds", "learned", "ended", "iqm_final", "iqm_peak", "adv_log_std_obs", "obs_saturation",
                "kl_adversary", "falls_after_protagonist", "falls_after_adversary"):
        np.testing.assert_allclose(summary[col].to_numpy(float), stored[col].to_numpy(float), rtol=1e-9,
                                   equal_nan=True, err_msg=col)
    assert (seeds.groupby("arm").size() == 10).all()
    # The counts are what the per-seed curves say, independently of the module's own bookkeeping.
    con = sqlite3.connect(f"file:{REF / 'gaussian' / 'registry.sqlite'}?mode=ro", uri=True)
    peaks = [max(v for (v,) in con.execute("select value from curves where run_id=? and kind='eval'", (rid,)))
             for (rid,) in con.execute("select run_id from runs where kind='train' and method='asa'")]
    con.close()
    assert int(summary.set_index("arm").loc["asa (gaussian, mean)", "learned"]) == sum(p >= 700 for p in peaks)


def _registry(tmp_path, train_values, eval_values):
    import json

    path = tmp_path / "registry.sqlite"
    con = sqlite3.connect(path)
    con.execute("create table runs (run_id, kind, method, seed, status, config_json)")
    con.execute("create table curves (run_id, step, kind, value)")
    cfg = {"method": "asa", "batch_size": 2, "num_minibatches": 1, "unroll_length": 5, "action_repeat": 1,
           "protagonist_phase": 1, "adversary_phase": 1}
    con.execute("insert into runs values ('r', 'train', 'asa', 0, 'completed', ?)", (json.dumps(cfg),))
    per_iter = 10
    for i, v in enumerate(train_values):  # iteration i is recorded at step (i + 1) * per_iter
        con.execute("insert into curves values ('r', ?, 'train', ?)", ((i + 1) * per_iter, v))
    for i, v in enumerate(eval_values):
        con.execute("insert into curves values ('r', ?, 'eval', ?)", ((i + 1) * per_iter, v))
    con.commit()
    con.close()
    return path


def test_falls_are_attributed_to_the_update_before_the_rollout(tmp_path):
    # Iterations 0..5; phases alternate protagonist (even) / adversary (odd). The fall at iteration
    # 3 follows iteration 2's update (protagonist's), the one at iteration 5 iteration 4's (also the
    # protagonist's); the drop of 100 at iteration 2 is under the bar.
    path = _registry(tmp_path, [0, 500, 400, 200, 600, 300], [10, 720, 300])
    seeds = ablation.per_seed(path, "asa", "arm")
    row = seeds.iloc[0]
    assert (row["falls_after_protagonist"], row["falls_after_adversary"]) == (2, 0)
    assert row["peak"] == 720 and row["final"] == 300 and row["learned"] and not row["ended"]
    path2 = _registry(tmp_path / "b", [0, 500, 300], [0]) if (tmp_path / "b").mkdir() is None else None
    row2 = ablation.per_seed(path2, "asa", "arm").iloc[0]
    assert (row2["falls_after_protagonist"], row2["falls_after_adversary"]) == (0, 1)  # after iteration 1's
