"""The shipped reference registry regenerates its report on this CPU, with the same numbers."""

import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]
REF = ROOT / "results" / "reference" / "quick-h200"


@pytest.mark.skipif(not (REF / "registry.sqlite").is_file(), reason="no reference registry shipped")
def test_reference_ships_again_and_regenerates_its_report(tmp_path):
    """Ship the reference again, as tools/ship_reference.py ships a new one, and compare the report."""
    import shutil

    work = tmp_path / "ref"  # never write into the repo
    # The reference ships median seeds only. To make the selection choose again, give every other
    # completed run a stand-in policy (a copy of a shipped one: ship_reference only measures and
    # copies them), so that all of them (~55 MB) exceed --max-mb 20 and only medians may stay.
    src = tmp_path / "src"
    shutil.copytree(REF, src, ignore=shutil.ignore_patterns("report"))
    shipped = sorted((src / "runs").glob("*/checkpoints/*"))
    assert shipped, "the reference ships no policy"
    import sqlite3 as _sqlite3

    with _sqlite3.connect(src / "registry.sqlite") as c:
        done = [r[0] for r in c.execute("select run_id from runs where status='completed'")]
    for run_id in done:
        if not (src / "runs" / run_id / "checkpoints").exists():
            shutil.copytree(shipped[0], src / "runs" / run_id / "checkpoints" / shipped[0].name)
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "ship_reference.py"), str(src), str(work),
                        "--suite", str(REF / "suite.toml"), "--max-mb", "20"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "median seed of each group only" in r.stdout
    # The shipped protagonists are the seeds the report's Table 2 (clean cell) names, found here
    # through the report's own median-seed code; the attackers shipped are those trained on them.
    cells = pd.read_csv(REF / "report" / "cells.csv")
    clean = cells[(cells.attack == "none") & (cells.eta == 0) & (cells.kappa == 0)
                  & (cells.mass_scale == 1) & (cells.damping_scale == 1)]
    import sqlite3

    con = sqlite3.connect(f"file:{REF / 'registry.sqlite'}?mode=ro&immutable=1", uri=True)
    runs = {r[0]: r[1:] for r in con.execute("select run_id, kind, parent, status from runs")}
    victims = {r for r in clean.run_id if runs[r][2] == "completed"}
    attackers = {r for r, (kind, parent, status) in runs.items()
                 if kind == "attack" and parent in victims and status == "completed"}
    kept = {p.name for p in (work / "runs").iterdir()}
    assert victims and kept == victims | attackers
    assert not list((work / "runs").glob("*/checkpoints/*/state"))  # policies only
    from asabench.registry import Registry
    from asabench.runner import load_policy

    cfg, policy, _ = load_policy(Registry(work), sorted(victims)[0])  # a shipped policy loads
    assert cfg.env == "PendulumSwingup" and policy["protagonist"]["params"]
    assert (work / "suite.toml").read_text() == (REF / "suite.toml").read_text()
    report = work / "report"
    assert (report / "index.html").is_file()
    for n in range(3, 9):
        assert (report / f"fig{n}_PendulumSwingup.png").is_file()
    for n in range(2, 6):
        pd.testing.assert_frame_equal(pd.read_csv(report / f"table{n}.csv"), pd.read_csv(REF / "report" / f"table{n}.csv"))
    cells = pd.read_csv(report / "cells.csv")
    ppo = cells[(cells.method == "ppo") & (cells.attack == "none") & (cells.mass_scale == 1) & (cells.damping_scale == 1)]
    # Table 2's PPO cell, recomputed from the stored per-episode returns: the median seed by mean
    # clean return (lower middle of an even count), then that seed's mean and population std
    import json

    import numpy as np

    per_seed = sorted((float(np.mean(json.loads(ret))), float(np.std(json.loads(ret))), seed)
                      for ret, seed in con.execute(
                          "select e.returns_json, r.seed from evaluations e join runs r using (run_id) "
                          "where r.method='ppo' and r.kind='train' and e.attack='none' and coalesce(e.eta, 0)=0 "
                          "and coalesce(e.kappa, 0)=0 and e.mass_scale=1 and e.damping_scale=1"))
    mean, sd, _ = per_seed[(len(per_seed) - 1) // 2]
    assert len(per_seed) == 3 and float(ppo["mean"].iloc[0]) == pytest.approx(mean, abs=1e-6)
    # and the figure the READMEs quote is that number
    quoted = f"{mean:.1f} ± {sd:.1f}"
    assert quoted in (REF.parent / "README.md").read_text() and quoted in (ROOT / "README.md").read_text()
    # Shipping over an existing reference keeps its logs (the registry cannot rebuild them).
    (work / "logs").mkdir()
    (work / "logs" / "call1.log").write_text("trained on a GPU")
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "ship_reference.py"), str(src), str(work),
                        "--suite", str(REF / "suite.toml"), "--max-mb", "20"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (work / "logs" / "call1.log").read_text() == "trained on a GPU"


def test_ship_reference_refuses_a_missing_registry(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "ship_reference.py"), str(tmp_path / "nope"),
                        str(tmp_path / "dest"), "--suite", str(ROOT / "suites" / "quick.toml")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "no registry" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "dest").exists()


@pytest.mark.skipif(not (REF / "registry.sqlite").is_file(), reason="no reference registry shipped")
def test_ship_reference_will_not_replace_a_folder_that_is_not_a_reference(tmp_path):
    other = tmp_path / "reference"  # e.g. the parent folder of all references, named by mistake
    (other / "quick-x").mkdir(parents=True)
    (other / "README.md").write_text("keep me")
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "ship_reference.py"), str(REF), str(other),
                        "--suite", str(REF / "suite.toml")], capture_output=True, text=True)
    assert r.returncode == 2 and "not a shipped reference" in r.stderr
    assert (other / "README.md").read_text() == "keep me" and (other / "quick-x").is_dir()


def test_ship_reference_rejects_a_bad_suite_file_and_size_in_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[suite\n")
    tool = str(ROOT / "tools" / "ship_reference.py")
    for extra in (["--suite", str(bad)], ["--suite", str(ROOT / "suites" / "quick.toml"), "--max-mb", "-3"]):
        r = subprocess.run([sys.executable, tool, str(REF), str(tmp_path / "dest"), *extra], capture_output=True, text=True)
        assert r.returncode == 2 and r.stderr.startswith("error: ") and "Traceback" not in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "dest").exists()


@pytest.mark.skipif(not (REF / "registry.sqlite").is_file(), reason="no reference registry shipped")
def test_ship_reference_drops_logs_of_an_unrelated_reference(tmp_path):
    from asabench.registry import Registry

    dest = tmp_path / "quick-x"  # a reference of other runs (an empty registry) with its logs
    Registry(dest)
    (dest / "suite.toml").write_text((REF / "suite.toml").read_text())
    (dest / "logs").mkdir()
    (dest / "logs" / "old.log").write_text("someone else's runs")
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "ship_reference.py"), str(REF), str(dest),
                        "--suite", str(REF / "suite.toml"), "--max-mb", "30"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "not kept" in r.stdout and not (dest / "logs").exists()
    assert (dest / "report" / "index.html").is_file()


@pytest.mark.skipif(not (REF / "registry.sqlite").is_file(), reason="no reference registry shipped")
def test_every_shipped_table_cell_is_the_median_seed_of_its_stored_episodes():
    # Every row of Tables 2-5, recomputed from the per-episode returns in the registry with plain
    # numpy, not the report's code: the seeds of the cell's protagonists (trained at the row's
    # budget), each seed's mean return under the row's attack and budget at nominal dynamics, the
    # median seed (lower middle of an even count), and its mean and population std.
    import json
    import sqlite3

    import numpy as np

    con = sqlite3.connect(f"file:{REF / 'registry.sqlite'}?mode=ro&immutable=1", uri=True)
    # The report's protocol also drops unfinished runs and breaks ties between several rows of
    # one seed; this reference has neither, so the plain query below is the whole protocol.
    assert {r for r in con.execute("select distinct status from runs")} == {("completed",)}
    # The paper's protocol: rows at the default threat model and attacker mode, with no optimised
    # artefact (the attack portfolio's own rows, stored since schema 5, are its verdict's, not the tables').
    paper = ("coalesce(threat, 'multiplicative') = 'multiplicative' and coalesce(attacker_mode, 'sample') = 'sample' "
             "and artifact is null")
    assert con.execute("select count(*) from (select 1 from evaluations where " + paper + " group by run_id, attack, "
                       "coalesce(eta, 0), coalesce(kappa, 0), mass_scale, damping_scale "
                       "having count(*) > 1)").fetchone()[0] == 0
    checked = 0
    for n in range(2, 6):
        table = pd.read_csv(REF / "report" / f"table{n}.csv")
        for row in table.itertuples():
            per_seed = sorted(
                (float(np.mean(json.loads(ret))), float(np.std(json.loads(ret))), seed)
                for ret, seed in con.execute(
                    "select e.returns_json, r.seed from evaluations e join runs r using (run_id) "
                    "where r.kind='train' and r.task=? and r.method=? and abs(coalesce(e.train_eta, 0)-?)<1e-9 "
                    "and abs(coalesce(e.train_kappa, 0)-?)<1e-9 and e.attack=? and abs(coalesce(e.eta, 0)-?)<1e-9 "
                    "and abs(coalesce(e.kappa, 0)-?)<1e-9 and e.mass_scale=1 and e.damping_scale=1 and "
                    + paper.replace("threat", "e.threat").replace("attacker_mode", "e.attacker_mode")
                    .replace("artifact", "e.artifact"),
                    (row.task, row.method, row.train_eta, row.train_kappa, row.attack, row.eval_eta, row.eval_kappa)))
            assert row.n_seeds == len(per_seed), (n, row)
            if not per_seed:
                assert np.isnan(row.mean) and row.ours == "—", (n, row)
                continue
            mean, sd, seed = per_seed[(len(per_seed) - 1) // 2]
            assert (row.median_seed, row.mean, row.std) == (seed, pytest.approx(mean, abs=1e-6),
                                                            pytest.approx(sd, abs=1e-6)), (n, row)
            assert row.ours == f"{mean:.1f} ± {sd:.1f}", (n, row)
            checked += 1
    assert checked >= 15  # the quick suite fills most cells of PendulumSwingup's four tables


def test_the_shipped_suite_finds_every_one_of_its_runs_in_the_reference(tmp_path):
    # A config key added since (entropy_estimator) must change neither the protagonists' ids nor
    # the victim hash their attackers are named by: else a resumed or rerun suite would retrain
    # the reference's 26 attacker groups instead of finding them.
    import shutil

    from asabench import suites
    from asabench.registry import Registry

    shutil.copy(REF / "registry.sqlite", tmp_path / "registry.sqlite")  # a dry run only reads it
    plan = suites.sweep(suites.load_suite(REF / "suite.toml"), Registry(tmp_path), dry_run=True, progress=False,
                        log=lambda *_: None)
    assert plan["train"] == {"cells": 5, "todo": 0, "steps_todo": 0}
    # Figure 5's cross-type attackers are now trained at each evaluated budget (issue 42): the
    # reference holds them at 0.05 only, so NR-PPO's observation and ATLA-PPO's action attackers at
    # 0.15 and 0.25 (2 x 2 groups of 3 seeds x 2e7 steps) are still to train, and their 12 cells wait.
    cfg_steps = 3 * 7 * 32 * 1024 * 25 * 4  # seeds x iterations x env steps per iteration of 2e7
    assert plan["attack"] == {"groups": 30, "todo": 4, "steps_todo": 4 * cfg_steps}
    assert plan["eval"]["todo"] == 0 and plan["eval"]["waiting"] == 12 and plan["eval"]["cells"] == 240
    # and the report's account of the suite agrees
    held = suites.progress_of(suites.load_suite(REF / "suite.toml"), Registry(tmp_path))
    assert held == {"train": (5, 5), "attackers": (26, 30), "evaluations": (240, 240), "waiting": 12}
