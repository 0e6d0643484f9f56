"""The attack portfolio (issue 42): its worst case is at most every member's result, its verdicts
reload unchanged, its hash follows its definition, bad requests are one line and store nothing,
evaluation ids of the default protocol are unchanged, and evaluations run at the run's precision.

One tiny trained protagonist (two seeds of CartpoleBalance NR-PPO, which earns returns before it
learns anything) and one portfolio run at scale 'tiny' serve every test that needs a policy."""

import json
import shutil
import sqlite3
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from asabench import portfolio as P
from asabench.cli import app
from asabench.evaluation import EvalCell
from asabench.registry import Registry, group_of, make_eval_id
from conftest import tiny_config

ROOT = Path(__file__).resolve().parents[1]
REF = ROOT / "results" / "reference" / "quick-h200"
cli = CliRunner()
ETA = KAPPA = 0.2
EPISODES = 4


def _quiet(*_):
    pass


@pytest.fixture(scope="module")
def verdicts(tmp_path_factory):
    from asabench import runner

    reg = Registry(tmp_path_factory.mktemp("portfolio") / "results")
    cfg = tiny_config(env="CartpoleBalance", method="nr", eta=ETA)
    ids = runner.train(cfg, [0, 1], reg, progress=False, log=_quiet)
    rows = P.run_portfolio(reg, [group_of(ids[0])], ETA, KAPPA, scale="tiny", episodes=EPISODES, log=_quiet)
    return reg, ids, rows


# -- the definition ------------------------------------------------------------------------------

def test_the_hash_is_stable_and_changes_with_every_member_setting():
    base = P.Portfolio("tiny")
    assert base.hash() == P.Portfolio("tiny").hash() == P.portfolio_hash("tiny") and len(base.hash()) == 64
    assert [m["name"] for m in base.definition()["members"]] == P.member_names()
    changed = [P.Portfolio("cpu"), P.Portfolio("paper"), P.Portfolio("tiny", version="2"),
               P.Portfolio("tiny", members=base.members[:-1]),
               P.Portfolio("tiny", sarsa=replace(base.sarsa, lr=1e-3)),
               P.Portfolio("tiny", sarsa=replace(base.sarsa, attack_restarts=2)),
               P.Portfolio("tiny", search=replace(base.search, gain=2.0)),
               P.Portfolio("tiny", pgd={**base.pgd, "restarts": 4})]
    hashes = {p.hash() for p in changed}
    assert len(hashes) == len(changed) and base.hash() not in hashes
    # An artefact is named by its own family's settings only: a new search setting keeps the Q.
    other = P.Portfolio("tiny", search=replace(base.search, gain=2.0))
    assert other.artifact_name("sarsa-obs") == base.artifact_name("sarsa-hybrid") == base.artifact_name("sarsa-obs")
    assert other.artifact_name("search-obs") != base.artifact_name("search-obs")
    # The scale shrinks only the optimisation budgets; the members and the PGD search stay.
    assert P.Portfolio("cpu").members == base.members and P.Portfolio("cpu").pgd == base.pgd


def test_cvar_is_the_mean_of_the_worst_tenth():
    assert P.cvar(list(range(20))) == 0.5  # the worst 2 of 20
    assert P.cvar([5.0, 1.0, 3.0]) == 1.0  # at least one episode
    assert P.cvar(np.arange(11.0)) == 0.5  # ceil(1.1) = 2


# -- the verdicts ----------------------------------------------------------------------------------

def test_the_worst_case_is_at_most_every_members_result_per_seed(verdicts):
    reg, ids, rows = verdicts
    assert [r["run_id"] for r in rows] == ids
    assert len({r["portfolio"] for r in rows}) == 1 and rows[0]["portfolio"] == P.portfolio_hash("tiny")
    for row in rows:
        assert list(row["members"]) == P.member_names()  # every member, in the portfolio's order
        present = {n: m for n, m in row["members"].items() if "absent" not in m}
        absent = {n: m["absent"] for n, m in row["members"].items() if "absent" in m}
        # no attacker was trained against the run: the learned members are absent, saying why
        assert set(absent) == {f"{a}{s}" for a in ("action", "obs", "naive-hybrid", "hybrid") for s in ("", ":mean")}
        assert all("asabench attack trains one" in why for why in absent.values())
        assert {"co-trained", "co-trained:mean", "mad-pgd", "sarsa-hybrid", "search-hybrid"} <= set(present)
        for name, m in present.items():
            assert row["worst_mean"] <= m["mean"], (name, row["worst_mean"], m["mean"])
            stored = reg.get_evaluation(m["eval_id"])
            assert stored["returns"] == m["returns"] and len(m["returns"]) == EPISODES
            assert stored["mean"] == pytest.approx(m["mean"])
        assert row["worst_mean"] == min(m["mean"] for m in present.values())
        assert row["members"][row["worst_attack"]]["mean"] == row["worst_mean"]
        assert row["cvar10"] <= row["worst_mean"] + 1e-9
        assert row["cvar10"] == pytest.approx(min(P.cvar(m["returns"]) for m in present.values()))
        # each member at its part of the budget
        assert (present["mad-pgd"]["eta"], present["mad-pgd"]["kappa"]) == (0.0, KAPPA)
        assert (present["search-action"]["eta"], present["search-action"]["kappa"]) == (ETA, 0.0)
        assert (present["co-trained"]["eta"], present["co-trained"]["kappa"]) == (ETA, 0.0)  # NR perturbs actions
        assert row["version"] == P.VERSION and row["scale"] == "tiny" and row["episodes"] == EPISODES
    # the attacks hurt: some member does worse than clean noise would (returns are not all equal)
    assert len({m["mean"] for r in rows for m in r["members"].values() if "mean" in m}) > 1


def test_stored_verdicts_reload_unchanged_and_a_rerun_reuses_everything(verdicts):
    reg, ids, rows = verdicts
    again = Registry(reg.root)  # a fresh handle: what is on disk
    for row in rows:
        got = again.get_robustness(row["run_id"], ETA, KAPPA, "multiplicative", row["portfolio"], EPISODES)
        assert got == row
        assert list(got["members"]) == list(row["members"])  # order kept too
    assert again.find_robustness(task="CartpoleBalance") == rows
    frame = again.robustness_frame()
    assert len(frame) == 2 and list(frame["members"]) == [r["members"] for r in rows]
    artefacts = sorted((reg.run_dir(ids[0]) / "portfolio").rglob("*.npz"))
    assert [p.parent.name.split("-")[0] for p in artefacts] == ["sarsa"] + ["search"] * 3
    stamps = [p.stat().st_mtime_ns for p in artefacts]
    n_evals = len(reg.find_evaluations())
    logs = []
    rerun = P.run_portfolio(reg, ids, ETA, KAPPA, scale="tiny", episodes=EPISODES, log=logs.append)
    assert not logs  # nothing optimised, compiled or evaluated again
    assert [p.stat().st_mtime_ns for p in artefacts] == stamps and len(reg.find_evaluations()) == n_evals
    strip = lambda r: {k: v for k, v in r.items() if k not in ("created", "code_version")}  # noqa: E731
    assert [strip(r) for r in rerun] == [strip(r) for r in rows]


def test_an_optimised_members_numbers_can_be_re_evaluated_from_its_artefact(verdicts):
    from asabench.evaluation import evaluate_cells

    reg, ids, rows = verdicts
    for name in ("sarsa-hybrid", "search-obs"):
        member = rows[0]["members"][name]
        stored = reg.get_evaluation(member["eval_id"])
        cell = EvalCell(ids[0], stored["attack"], stored["eta"], stored["kappa"], episodes=EPISODES,
                        artifact=stored["artifact"])
        assert make_eval_id(cell.spec()) == member["eval_id"]
        [eid] = evaluate_cells(reg, [cell], force=True, log=_quiet)
        assert reg.get_evaluation(eid)["returns"] == pytest.approx(member["returns"], abs=1e-4)


def test_the_cli_prints_each_seeds_members_and_worst_case(verdicts):
    reg, ids, rows = verdicts
    result = cli.invoke(app, ["robustness", "--run", group_of(ids[0]), "--eta", str(ETA), "--kappa", str(KAPPA),
                              "--scale", "tiny", "--episodes", str(EPISODES), "--results", str(reg.root)],
                        env={"COLUMNS": "250"})
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    for row in rows:
        assert (f"{row['run_id']}: worst case {row['worst_mean']:.1f} by {row['worst_attack']}; "
                f"CVaR10 {row['cvar10']:.1f}") in text, text
    assert "◀ worst" in result.output and "absent" in result.output and "over 2 seeds: median worst case" in text
    # a white-box PGD member through `eval`: the portfolio's cell, found stored
    result = cli.invoke(app, ["eval", "--run", ids[0], "--attack", "mad-pgd", "--kappa", str(KAPPA), "--episodes",
                              str(EPISODES), "--results", str(reg.root)], env={"COLUMNS": "250"})
    assert result.exit_code == 0, result.output
    mean = rows[0]["members"]["mad-pgd"]["mean"]
    assert f"mad-pgd eta=0 kappa={KAPPA:g}: {mean:.1f}" in result.output and "stored earlier" in result.output


def test_the_report_tabulates_and_draws_the_portfolio(verdicts, tmp_path):
    import subprocess
    import sys

    import pandas as pd

    from asabench.report.build import build_report

    reg, ids, rows = verdicts
    manifest = build_report(reg.root, tmp_path / "report")
    out = tmp_path / "report"
    frame = pd.read_csv(out / "robustness.csv")
    assert len(frame) == 1 and int(frame["n_seeds"].iloc[0]) == 2
    worst = [r["worst_mean"] for r in rows]
    assert frame["worst_iqm"].iloc[0] == pytest.approx(np.mean(worst)) and frame["worst_min"].iloc[0] == pytest.approx(min(worst))
    assert frame["strongest_iqm"].iloc[0] >= frame["worst_iqm"].iloc[0] - 1e-9
    assert str(out / "portfolio_CartpoleBalance.png") in manifest["figures"]
    assert "Worst case over the attack portfolio" in (out / "index.md").read_text()
    check = subprocess.run([sys.executable, str(ROOT / "tools" / "check_report.py"), str(out)], capture_output=True,
                           text=True)
    assert check.returncode == 0, check.stdout


def test_portfolio_frame_aggregates_over_seeds_and_budgets():
    import pandas as pd

    from asabench.report.robustness import portfolio_display, portfolio_frame

    rows = []
    for b, base in ((0.05, 300.0), (0.15, 100.0), (0.25, 50.0)):
        for seed, shift in enumerate((0.0, 10.0, 20.0)):
            members = {"random-hybrid": {"mean": base + 400 + shift, "returns": [base + 400 + shift] * 10},
                       "search-hybrid": {"mean": base + shift, "returns": [base + shift] * 9 + [0.0]},
                       "mad-pgd": {"mean": base + 30 - 3 * shift, "returns": [base + 30 - 3 * shift] * 10},
                       "hybrid": {"absent": "no attacker"}}
            worst = min((m["mean"], n) for n, m in members.items() if "mean" in m)
            rows.append(dict(run_id=f"r-s{seed}", task="T", method="ppo", train_eta=0.0, train_kappa=0.0, seed=seed,
                             eta=b, kappa=b, threat="multiplicative", portfolio="abc", version="1", scale="cpu",
                             worst_attack=worst[1], worst_mean=worst[0], cvar10=0.0, members=members, episodes=10,
                             created=float(seed)))
    frame = portfolio_frame(pd.DataFrame(rows))
    assert list(frame["eta"]) == [0.05, 0.15, 0.25] and set(frame["n_seeds"]) == {3}
    # seeds' worst at 0.05: 300 (search), 300 and 270 (mad-pgd): IQM (the mean of three) 290, median 300;
    # mad-pgd's own means 330, 300, 270 (IQM 300) beat search's 300, 310, 320 (310), but not the per-seed min
    first = frame.iloc[0]
    assert first["worst_iqm"] == pytest.approx(290.0) and first["worst_median"] == 300.0
    assert first["most_often_worst"] == "mad-pgd" and first["most_often_count"] == 2
    assert first["strongest_attack"] == "mad-pgd" and first["strongest_iqm"] == pytest.approx(300.0)
    assert first["absent_members"] == "hybrid"
    y = frame["worst_iqm"].to_numpy()
    expected = (0.1 * (y[0] + y[1]) / 2 + 0.1 * (y[1] + y[2]) / 2) / 0.2
    assert frame["auc"].tolist() == pytest.approx([expected] * 3) and set(frame["auc_budgets"]) == {3}
    shown = portfolio_display(frame)
    assert shown["Most often worst"].iloc[0] == "mad-pgd (2/3)" and shown["AUC"].iloc[0] == f"{expected:.1f}"


# -- bad input ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("args,expect", [
    (["--threat", "linf"], "unknown observation threat model 'linf'; valid: multiplicative, additive"),
    (["--eta", "0"], "budget eta=0 is out of range: the portfolio's budgets eta and kappa must both lie in (0, 1]"),
    (["--kappa", "1.5"], "budget kappa=1.5 is out of range"),
    (["--kappa", "-0.1"], "budget kappa=-0.1 is out of range"),
    (["--scale", "huge"], "unknown portfolio scale 'huge'; valid: paper, cpu, tiny"),
    (["--episodes", "0"], "--episodes must be positive"),
    (["--run", "nosuch"], "no training run 'nosuch'"),
])
def test_a_bad_request_is_one_line_and_stores_nothing(args, expect, tmp_path):
    reg = Registry(tmp_path / "reg")
    _fake_run(reg, "pendulumswingup-ppo-aaaa-s0")
    base = {"--run": "pendulumswingup-ppo-aaaa-s0", "--eta": "0.1", "--kappa": "0.1"}
    flags = dict(zip(args[::2], args[1::2]))
    argv = ["robustness"] + [x for k, v in {**base, **flags}.items() for x in (k, v)] + ["--results", str(reg.root)]
    _refused(argv, expect, reg)


def _fake_run(reg, run_id, kind="train", complete=True, parent=None):
    reg.claim_run(run_id, kind=kind, task="PendulumSwingup", method="ppo" if kind == "train" else "asa", eta=0.0,
                  kappa=0.0, seed=0, config={}, code_version=None, packages=None, device=None, num_timesteps=100,
                  parent=parent)
    if complete:
        reg.complete_run(run_id, 100)


def _refused(argv, expect, reg):
    result = cli.invoke(app, argv, env={"COLUMNS": "300"})
    assert result.exit_code == 2, result.output
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    assert expect in " ".join(result.output.split()), result.output
    assert "Traceback" not in result.output
    assert reg.find_robustness() == [] and reg.find_evaluations() == []
    assert not list(reg.runs_root.rglob("portfolio"))


def test_runs_the_portfolio_cannot_attack_are_refused(tmp_path, verdicts):
    reg = Registry(tmp_path / "reg")
    _fake_run(reg, "pendulumswingup-ppo-aaaa-s0")
    _fake_run(reg, "pendulumswingup-ppo-bbbb-s0", complete=False)
    _fake_run(reg, "pendulumswingup-asa-cccc-s0", kind="attack", parent="pendulumswingup-ppo-aaaa-s0")
    common = ["--eta", "0.1", "--kappa", "0.1", "--results", str(reg.root)]
    _refused(["robustness", "--run", "pendulumswingup-ppo-aaaa-s0", *common], "has no complete checkpoint", reg)
    _refused(["robustness", "--run", "pendulumswingup-ppo-bbbb-s0", *common], "is being trained by pid", reg)
    _refused(["robustness", "--run", "pendulumswingup-asa-cccc-s0", *common],
             "is an attacker; the portfolio attacks a protagonist", reg)
    # completed*: a completed run whose final checkpoint was removed (a copy of the fixture's run)
    src, ids, _ = verdicts
    copy = Registry(tmp_path / "copy")
    with sqlite3.connect(src.db_path) as a, sqlite3.connect(copy.db_path) as b:
        a.backup(b)  # the live registry's WAL included
    with sqlite3.connect(copy.db_path) as conn:
        conn.execute("DELETE FROM robustness")
        conn.execute("DELETE FROM evaluations")
    shutil.copytree(src.run_dir(ids[0]) / "checkpoints", copy.run_dir(ids[0]) / "checkpoints")
    final = sorted((copy.run_dir(ids[0]) / "checkpoints").iterdir())[-1]
    shutil.rmtree(final)
    _refused(["robustness", "--run", ids[0], "--eta", "0.1", "--kappa", "0.1", "--results", str(copy.root)],
             "its final policy is gone", copy)


def test_the_portfolio_is_not_an_attack_kind(tmp_path):
    Registry(tmp_path)
    result = cli.invoke(app, ["eval", "--run", "x", "--attack", "portfolio", "--results", str(tmp_path)])
    assert result.exit_code == 2 and "asabench robustness --run ID --eta E --kappa K" in " ".join(result.output.split())
    for args, expect in ((["--attack", "mad-pgd", "--kappa", "0.1", "--threat", "l2"], "unknown observation threat model 'l2'"),
                         (["--attack", "mad-pgd", "--kappa", "0.1", "--attacker-mode", "mean"],
                          "--attacker-mode mean is for learned and co-trained attackers, not 'mad-pgd'"),
                         (["--attack", "search-obs", "--kappa", "0.1", "--scale", "big"], "unknown portfolio scale 'big'")):
        result = cli.invoke(app, ["eval", "--run", "x", *args, "--results", str(tmp_path)], env={"COLUMNS": "300"})
        assert result.exit_code == 2 and expect in " ".join(result.output.split()), result.output


def test_robustness_help_has_examples():
    result = cli.invoke(app, ["robustness", "--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0 and "Examples" in result.output and "asabench robustness" in result.output
    assert "<bool>" not in result.output


def test_check_cell_refuses_what_no_evaluation_can_run():
    from asabench.attacks import AttackError
    from asabench.evaluation import check_cell

    for cell, expect in ((EvalCell("r", "mad", 0.0, 0.1, threat="linf"), "unknown observation threat model 'linf'; "
                                                                         "valid: multiplicative, additive"),
                         (EvalCell("r", "mad", 0.0, 0.1, threat="additive", backend="dm_control"), "mjx backend only"),
                         (EvalCell("r", "random-obs", 0.0, 0.1, attacker_mode="mean"), "attacker mode 'mean' is for"),
                         (EvalCell("r", "hybrid", 0.1, 0.1, attacker_mode="greedy"), "unknown attacker mode 'greedy'"),
                         (EvalCell("r", "sarsa-obs", 0.0, 0.1), "optimised against each victim first"),
                         (EvalCell("r", "mad", 0.0, 0.1, artifact="x"), "an artefact goes only with")):
        with pytest.raises(AttackError, match=None) as info:
            check_cell(cell)
        assert expect in str(info.value) and "\n" not in str(info.value)


# -- evaluation ids and precision --------------------------------------------------------------------

@pytest.mark.skipif(not (REF / "registry.sqlite").is_file(), reason="no reference registry shipped")
def test_the_default_protocol_leaves_every_stored_evaluation_id_unchanged(tmp_path):
    # The shipped reference's rows from before schema 5 (threat, attacker mode and artefact at their
    # defaults, NULL in the file) keep the ids they were stored under; its portfolio rows (stored at
    # schema 5) carry their own fields in the id.
    shutil.copy(REF / "registry.sqlite", tmp_path / "registry.sqlite")  # never open the shipped file itself
    before = sqlite3.connect(f"file:{REF / 'registry.sqlite'}?mode=ro&immutable=1", uri=True)
    old = {r[0]: r[1:] for r in before.execute("select eval_id, returns_json, mean from evaluations")}
    reg = Registry(tmp_path)  # migrates the copy to this schema, if it is older
    with sqlite3.connect(reg.db_path) as conn:
        from asabench.registry import SCHEMA_VERSION

        assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == 5
    rows = reg.find_evaluations()
    assert len(rows) == len(old) > 200
    legacy = 0
    for row in rows:
        cell = EvalCell(row["run_id"], row["attack"], row["eta"], row["kappa"], row["attacker"], row["mass_scale"],
                        row["damping_scale"], row["episodes"], row["deterministic"], row["backend"],
                        threat=row["threat"], attacker_mode=row["attacker_mode"], artifact=row["artifact"])
        assert make_eval_id(cell.spec()) == row["eval_id"]
        assert (json.dumps(row["returns"]), row["mean"]) == old[row["eval_id"]]
        if (row["threat"], row["attacker_mode"], row["artifact"]) != ("multiplicative", "sample", None):
            continue
        legacy += 1
        assert cell.spec() == {k: getattr(cell, k) for k in cell.__dataclass_fields__
                               if k not in ("threat", "attacker_mode", "artifact")}
        others = {make_eval_id(replace(cell, threat="additive").spec()),
                  make_eval_id(replace(cell, attacker_mode="mean").spec()),
                  make_eval_id(replace(cell, artifact="search-x").spec())}
        assert row["eval_id"] not in others and len(others) == 3
    assert legacy >= 252  # every cell of the suite as shipped before the portfolio


def test_evaluation_runs_at_the_runs_precision_whatever_the_callers(verdicts, monkeypatch):
    import jax

    from asabench import compiling
    from asabench.evaluation import evaluate_cells

    reg, ids, _ = verdicts
    texts = []
    original = compiling.compile_together

    def spy(lowered):
        texts.extend(low.as_text() for low in lowered)
        return original(lowered)

    monkeypatch.setattr(compiling, "compile_together", spy)
    before = jax.config.jax_default_matmul_precision
    with jax.default_matmul_precision("default"):  # a caller's scope must not leak into the programs
        evaluate_cells(reg, [EvalCell(ids[0], "random-hybrid", 0.1, 0.1, episodes=3)], force=True, log=_quiet)
    assert jax.config.jax_default_matmul_precision == before
    dots = [line for t in texts for line in t.splitlines() if "dot_general" in line]
    assert texts and dots, "no program with a matrix product was compiled"
    assert all("precision = [HIGHEST, HIGHEST]" in line for line in dots), [d for d in dots if "HIGHEST" not in d][:3]


def test_a_schema_4_registry_gains_the_new_columns_and_table_and_keeps_its_ids(tmp_path):
    reg = Registry(tmp_path)
    reg.claim_run("t-ppo-aaaa-s0", kind="train", task="T", method="ppo", eta=0.0, kappa=0.0, seed=0, config={},
                  code_version=None, packages=None, device=None, num_timesteps=100)
    spec = EvalCell("t-ppo-aaaa-s0", "random-obs", 0.0, 0.1, episodes=2).spec()
    eid = reg.put_evaluation({**spec, "returns": [1.0, 2.0]})
    conn = sqlite3.connect(reg.db_path)
    with conn:  # what a registry of schema 4 looks like
        for col in ("threat", "attacker_mode", "artifact"):
            conn.execute(f"ALTER TABLE evaluations DROP COLUMN {col}")
        conn.execute("DROP TABLE robustness")
        conn.execute("PRAGMA user_version = 4")
    conn.close()
    again = Registry(tmp_path)
    row = again.get_evaluation(eid)
    assert row["returns"] == [1.0, 2.0] and (row["threat"], row["attacker_mode"], row["artifact"]) == \
        ("multiplicative", "sample", None)
    assert make_eval_id(spec) == eid and again.has_evaluation(spec) and again.find_robustness() == []
    additive = EvalCell("t-ppo-aaaa-s0", "random-obs", 0.0, 0.1, episodes=2, threat="additive").spec()
    other = again.put_evaluation({**additive, "returns": [0.5, 0.5]})
    assert other != eid and again.get_evaluation(other)["threat"] == "additive"
    frame = again.evaluations_frame().set_index("eval_id")
    assert frame.loc[eid, "threat"] == "multiplicative" and frame.loc[other, "threat"] == "additive"
