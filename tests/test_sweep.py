"""Several sweeps on one registry: a cell held by a live process is skipped, not fatal."""

import math
import re
from pathlib import Path

import pytest

from asabench import runner, suites
from asabench.registry import Registry, RunBusyError

ROOT = Path(__file__).resolve().parents[1]


def test_sweep_skips_a_cell_another_process_holds(monkeypatch, tmp_path):
    suite = suites.load_suite(ROOT / "suites" / "smoke.toml")
    cells = suites.protagonists(suite).cells
    assert len(cells) >= 2
    calls, lines = [], []

    def fake_train(cfg, seeds, registry, **kw):
        calls.append(cfg.hash())
        if len(calls) == 1:
            raise RunBusyError(f"run {cfg.env} is running under pid 1")

    monkeypatch.setattr(runner, "train", fake_train)
    suites.sweep(suite, Registry(tmp_path / "results"), only="train", progress=False, log=lines.append)
    assert len(calls) == len(cells)  # the busy first cell did not stop the others
    assert sum("held by another process" in str(ln) for ln in lines) == 1
    assert "1 cell(s) skipped while another process held them" in str(lines[-1])  # and the summary says to rerun


def test_sweep_goes_on_past_a_cell_whose_seed_diverged(monkeypatch, tmp_path):
    suite = suites.load_suite(ROOT / "suites" / "smoke.toml")
    cells = suites.protagonists(suite).cells
    calls, lines = [], []

    def fake_train(cfg, seeds, registry, **kw):
        calls.append(cfg.hash())
        if len(calls) == 1:
            raise runner.TrainingDiverged("1 seed(s) diverged, the others are stored: x-s1 diverged: ...")

    monkeypatch.setattr(runner, "train", fake_train)
    suites.sweep(suite, Registry(tmp_path / "results"), only="train", progress=False, log=lines.append)
    assert len(calls) == len(cells)
    t, m = cells[0][:2]
    assert sum("x-s1 diverged" in str(ln) for ln in lines) == 1
    assert f"a seed diverged in 1 cell(s) (train {t} {m})" in str(lines[-1])


PLAN = """
[suite]
name = "plan"
tasks = ["PendulumSwingup"]
seeds = "0-1"
budgets = [0.1]
table_budget = { PendulumSwingup = 0.1 }
[train]
num_timesteps = 1000
[methods]
ppo = "clean"
[attack]
steps = 1000
kinds = ["hybrid"]
fig6 = ["random-hybrid", "hybrid"]
fig5 = false
[eval]
episodes = 2
mass_scales = [0.5]
damping_scales = []
cotrained = false
whitebox = []
dm_control = false
"""


def test_dry_run_before_training_counts_the_whole_evaluation_plan(tmp_path):
    path = tmp_path / "plan.toml"
    path.write_text(PLAN)
    suite = suites.load_suite(path)
    summary = suites.sweep(suite, Registry(tmp_path / "results"), dry_run=True, progress=False, log=lambda *_: None)
    # Per seed: clean, mass 0.5, random-hybrid at 0.1, and one learned hybrid attacker cell that
    # Table 3 and Figure 6 share (counted once): 4 cells x 2 seeds, none of them ready yet.
    assert summary["eval"] == {"cells": 0, "todo": 0, "waiting": 8}


def test_eval_stage_skips_runs_whose_weights_were_not_carried(monkeypatch, tmp_path):
    """A run the packer left without weights costs only its own cells, named in the log."""
    path = tmp_path / "plan.toml"
    path.write_text(PLAN)
    suite = suites.load_suite(path)
    reg = Registry(tmp_path / "results")
    victims = suites.protagonists(suite).ids(suite)
    for seed, run_id in enumerate(victims):
        reg.claim_run(run_id, kind="train", task="PendulumSwingup", method="ppo", eta=0.0, kappa=0.0, seed=seed,
                      config={}, code_version=None, packages=None, device=None, num_timesteps=1000)
        if seed == 0:  # only seed 0 keeps a checkpoint
            d = reg.run_dir(run_id) / "checkpoints" / "00000001"
            d.mkdir(parents=True)
            (d / "description.json").write_text("{}")
        reg.complete_run(run_id, 1000)
    evaluated, lines = [], []
    monkeypatch.setattr(suites, "evaluate_cells", lambda registry, cells, log: evaluated.extend(cells))
    suites.sweep(suite, reg, only="eval", progress=False, log=lambda m: lines.append(str(m)))
    assert evaluated and {c.run_id for c in evaluated} == {victims[0]}
    assert len(evaluated) == 3  # clean, mass 0.5 and random-hybrid; the learned cell waits for its attacker
    [skip] = [ln for ln in lines if "no checkpoint here" in ln]
    assert victims[1] in skip and victims[0] not in skip


def test_every_shipped_suite_loads_and_plans_work(tmp_path):
    """A suite file that no test reads can rot: each one under suites/ must load and, on an empty
    registry, plan training for every method it names (building each cell's config validates it) and
    an evaluation for every seed."""
    files = sorted((ROOT / "suites").glob("*.toml"))
    assert {f.stem for f in files} >= {"smoke", "quick", "paper", "stability"}
    for f in files:
        suite = suites.load_suite(f)
        plan = suites.sweep(suite, Registry(tmp_path / f.stem), dry_run=True, progress=False, log=lambda *_: None)
        cells = suites.protagonists(suite).cells
        assert plan["train"]["cells"] == plan["train"]["todo"] == len(cells) and cells, f.name
        # every run trains at least its num_timesteps, in whole iterations: less than one more
        low = sum(len(suite.seeds) * c.num_timesteps for *_, c in cells)
        high = sum(len(suite.seeds) * (c.num_timesteps + c.env_steps_per_iteration) for *_, c in cells)
        assert low <= plan["train"]["steps_todo"] < high, f.name
        assert {m for _, m, *_ in cells} == set(suite.methods), f.name
        # Before training nothing can be evaluated, but every protagonist seed waits for a clean cell.
        assert plan["eval"]["cells"] == 0 and plan["eval"]["waiting"] >= len(cells) * len(suite.seeds), f.name
    stability = suites.load_suite(ROOT / "suites" / "stability.toml")
    plan = suites.sweep(stability, Registry(tmp_path / "again"), dry_run=True, progress=False, log=lambda *_: None)
    assert plan["attack"]["groups"] == 0 and plan["eval"]["waiting"] == 3 * 10  # clean only, no attackers


@pytest.mark.parametrize("text,expect", [
    ('[suite]\ntasks = ["CartpoleBalance"]\ntable_budget = { CartpoleBalance = 0.1 }\n', "names no methods"),
    ('[suite]\ntasks = ["CartpoleBalance"]\ntable_budget = { CartpoleBalance = 0.1 }\n[methods]\nppo = "clean"\n'
     '[train.CartpolBalance]\nnum_envs = 8\n', "[train.CartpolBalance] names no task of this suite"),
    ('[suite]\ntasks = ["CartpoleBalance"]\ntable_budget = { CartpoleBalance = "a tenth" }\n[methods]\nppo = "clean"\n',
     "[suite] table_budget of CartpoleBalance must be a number (got 'a tenth')"),
    ('[suite]\ntasks = ["CartpoleBalance"]\ntable_budget = 0.1\n[methods]\nppo = "clean"\n',
     "[suite] table_budget must be a table of task = budget, e.g. table_budget = { CartpoleBalance = 0.05 }"),
    ('[suite]\ntasks = ["CartpoleBalance"]\ntable_budget = { CartpoleBalance = 0.1, CartpoleBalanse = 0.2 }\n'
     '[methods]\nppo = "clean"\n', "[suite] table_budget names CartpoleBalanse, not a task of this suite"),
    ('[suite]\ntasks = ["CartpoleBalance", "CartpoleBalance"]\ntable_budget = { CartpoleBalance = 0.1 }\n'
     '[methods]\nppo = "clean"\n', "[suite] tasks names CartpoleBalance more than once"),
    ('[suite]\ntasks = ["CartpoleBalance"]\nbudgets = [true]\ntable_budget = { CartpoleBalance = 0.1 }\n'
     '[methods]\nppo = "clean"\n', "[suite] budgets must be a list of numbers (got [True])"),
    ('[suite]\ntasks = ["CartpoleBalance"]\ntable_budget = { CartpoleBalance = 0 }\n[methods]\nppo = "clean"\n',
     "table_budget of CartpoleBalance must lie in (0, 1] (got 0)"),
    ('[suite]\ntasks = ["CartpoleBalance"]\ntable_budget = { CartpoleBalance = 0.1 }\n[methods]\nnr = "clean"\n',
     "needs a positive budget eta"),
    ('[suite]\ntasks = ["CartpoleBalance"]\ntable_budget = { CartpoleBalance = 0.1 }\n[methods]\nppo = "clean"\n'
     '[attack]\nkinds = ["fgsm"]\n', "unknown attack 'fgsm'"),
    ('[suite]\ntasks = "CartpoleBalance"\n[methods]\nppo = "clean"\n',
     "[suite] tasks must be a list, e.g. tasks = [...] (got 'CartpoleBalance')"),
    ('[suite]\ntasks = []\n[methods]\nppo = "clean"\n', "names no tasks: [suite] tasks = [...]; valid: "),
    ('[suite]\ntasks = ["CartpoleBalance"]\nbudgets = 0.1\ntable_budget = { CartpoleBalance = 0.1 }\n'
     '[methods]\nppo = "clean"\n', "[suite] budgets must be a list"),
])
def test_a_malformed_suite_is_one_clear_error(text, expect, tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    # every one of these is a ConfigError or AttackError: the CLI prints it as one line, exit 2
    with pytest.raises(ValueError, match=re.escape(expect)):
        suite = suites.load_suite(path)
        suites.sweep(suite, Registry(tmp_path / "reg"), dry_run=True, progress=False, log=lambda *_: None)


_OK = '[suite]\ntasks = ["CartpoleBalance"]\ntable_budget = { CartpoleBalance = 0.1 }\n[methods]\nppo = "clean"\n'


@pytest.mark.parametrize("extra,expect", [
    ('[attack]\nsteps = -5\n', "[attack] steps must be positive (got -5)"),
    ('[attack]\ntrain = { num_envz = 3 }\n', "unknown config key 'num_envz'"),
    ('[attack]\ntrain = { num_envs = -3 }\n', "config key 'num_envs' must be positive (got -3)"),
    ('[attack]\nfig5 = "no"\n', "[attack] fig5 must be true or false (got 'no')"),
    ('[eval]\nepisodes = 0\n', "[eval] episodes must be positive (got 0)"),
    ('[eval]\nmass_scales = [0.5, 9.0]\n', "[eval] mass_scales / damping_scales: a mass scale must lie in"),
    ('[eval]\ndm_control = 1\n', "[eval] dm_control must be true or false (got 1)"),
    # a bare string where a list goes used to be read one character at a time ("unknown attack 'h'")
    ('[attack]\nfig6 = "hybrid"\n', "[attack] fig6 must be a list, e.g. fig6 = [...] (got 'hybrid')"),
    ('[eval]\nwhitebox = "mad"\n', "[eval] whitebox must be a list"),
    ('[eval]\nmass_scales = "x"\n', "[eval] mass_scales must be a list"),
    ('[eval]\ndamping_scales = ["x"]\n', "[eval] damping_scales must be a list of numbers (got ['x'])"),
    ('[attack]\nsteps = "abc"\n', "[attack] steps must be a number (got 'abc')"),
    ('[eval]\nepisodes = "20"\n', "[eval] episodes must be a number (got '20')"),
    ('[attack]\nsteps = inf\n', "[attack] steps must be a whole number (got inf)"),
    # TOML values of the wrong type are errors, not coerced (true as 1, 32.7 as 32, 2 as true)
    ('[train]\nnum_envs = true\n', "config key 'num_envs' expects a whole number, got True"),
    ('[train]\npolicy_hidden_layer_sizes = [32.7, 32]\n', "config key 'policy_hidden_layer_sizes' expects a comma-separated list"),
    ('[train]\nnormalize_observations = 2\n', "config key 'normalize_observations' expects true or false, got 2"),
    ('[eval]\nepisodes = 8.7\n', "[eval] episodes must be a whole number (got 8.7)"),
    ('[attack]\ntrain = 5\n', "[attack] train must be a table of config keys"),
    # each list feeds one stage, which would otherwise fail only when it came
    ('[attack]\nkinds = ["hybrid", "none"]\n', "[attack] kinds cannot name 'none' (none); valid: action, obs,"),
    ('[attack]\nkinds = [1]\n', "[attack] kinds must be a list of attack names (got 1)"),
    ('[attack]\nfig6 = ["co-trained"]\n', "[attack] fig6 cannot name 'co-trained' (co-trained); valid: random-obs"),
    ('[eval]\nwhitebox = ["hybrid"]\n', "[eval] whitebox cannot name 'hybrid' (learned); valid: mad, critic,"),
])
def test_values_of_later_stages_are_checked_when_the_suite_loads(extra, expect, tmp_path):
    # not only when the attack or eval stage reaches them, after hours of training
    path = tmp_path / "bad.toml"
    path.write_text(_OK + extra)
    with pytest.raises(ValueError, match=re.escape(expect)):
        suites.load_suite(path)
    path.write_text(_OK)
    suites.load_suite(path)  # the same suite without the bad value loads


def test_a_dry_run_leaves_no_registry_behind(tmp_path):
    from typer.testing import CliRunner

    from asabench.cli import app

    where = tmp_path / "not-yet"
    result = CliRunner().invoke(app, ["sweep", "suites/smoke.toml", "--dry-run", "--results", str(where)],
                                env={"COLUMNS": "300"})
    assert result.exit_code == 0, result.output
    assert "train 0/8 cells done" in result.output and "every cell is to run" in result.output
    assert not where.exists()


def test_attackers_trained_under_other_attack_settings_are_not_this_suites(tmp_path):
    # Attackers of the right kind and budget, but 1000 steps long: a suite that asks for 2000
    # must train its own, not report the attack stage done and evaluate the short ones.
    from asabench.attacks import get_attack

    (tmp_path / "a.toml").write_text(PLAN)
    (tmp_path / "b.toml").write_text(PLAN.replace("[attack]\nsteps = 1000", "[attack]\nsteps = 2000"))
    short, longer = suites.load_suite(tmp_path / "a.toml"), suites.load_suite(tmp_path / "b.toml")
    reg = Registry(tmp_path / "reg")
    prot = suites.protagonists(short)
    for s, v in enumerate(prot.ids(short)):
        reg.claim_run(v, kind="train", task="PendulumSwingup", method="ppo", eta=0.0, kappa=0.0, seed=s, config={},
                      code_version=None, packages=None, device=None, num_timesteps=1000)
        reg.complete_run(v, 1000)
    [(ids, kind, eta, kappa)] = suites.attacker_jobs(short, prot)
    made = suites.expected_attackers(short, prot)
    for s, v in enumerate(ids):
        reg.claim_run(made[(v, kind, eta, kappa)], kind="attack", task="PendulumSwingup", method=get_attack(kind).method,
                      eta=eta, kappa=kappa, seed=s, config={}, code_version=None, packages=None, device=None,
                      num_timesteps=1000, parent=v)
        reg.complete_run(made[(v, kind, eta, kappa)], 1000)
    quiet = dict(dry_run=True, progress=False, log=lambda *_: None)
    assert suites.sweep(short, reg, **quiet)["attack"] == {"groups": 1, "todo": 0, "steps_todo": 0}
    # the attackers left to train, in whole iterations of the victims' rollout shape, every seed
    per_iteration = prot.cells[0][4].env_steps_per_iteration
    steps = len(ids) * math.ceil(2000 / per_iteration) * per_iteration
    assert suites.sweep(longer, reg, **quiet)["attack"] == {"groups": 1, "todo": 1, "steps_todo": steps}
    assert not set(suites.expected_attackers(longer, prot).values()) & set(made.values())
    # and the evaluation stage waits for the longer attackers instead of taking the short ones
    cells, _ = suites.eval_cells(longer, prot, reg)
    assert cells and not {c.attacker for c in cells} & set(made.values())


def test_dry_run_says_how_many_env_steps_each_stage_has_left(tmp_path):
    suite = suites.load_suite(ROOT / "suites" / "smoke.toml")
    lines = []
    plan = suites.sweep(suite, Registry(tmp_path / "reg"), dry_run=True, progress=False, log=lines.append)
    # smoke: 8 cells x 2 seeds x 160,000 steps, in whole iterations of 32 x 4 x 16 x 2 = 4,096 steps
    assert plan["train"]["steps_todo"] == 8 * 2 * 40 * 4096
    assert any(line.endswith("; 2.62e6 env steps left to train") for line in map(str, lines)), lines
    assert [suites._steps(n) for n in (0, 512, 1000, 160_000, 35_323_904_000)] == ["0", "512", "1e3", "1.6e5", "3.53e10"]


def test_dry_run_counts_only_what_a_resumed_cell_has_left(tmp_path):
    """A completed seed is skipped and the others resume from their newest shared checkpoint
    (runner.train), so a half-done cell must not be counted from zero."""
    from asabench.checkpoint import DESCRIPTION

    suite = suites.load_suite(ROOT / "suites" / "smoke.toml")
    reg = Registry(tmp_path / "reg")
    quiet = dict(dry_run=True, progress=False, log=lambda *_: None)
    before = suites.sweep(suite, reg, **quiet)["train"]["steps_todo"]
    *_, cfg = suites.protagonists(suite).cells[0]
    done, running = runner.run_ids(cfg, suite.seeds)
    for seed, run_id in enumerate((done, running)):
        reg.claim_run(run_id, kind="train", task="CartpoleBalance", method=cfg.method, eta=cfg.eta, kappa=cfg.kappa,
                      seed=seed, config={}, code_version=None, packages=None, device=None, num_timesteps=160_000)
    reg.complete_run(done, 160_000)
    for it in (20, 39):  # the running seed checkpointed at iterations 20 and 39 of 40
        d = reg.run_dir(running) / "checkpoints" / f"{it:08d}"
        d.mkdir(parents=True)
        (d / DESCRIPTION).write_text("{}")
    after = suites.sweep(suite, reg, **quiet)["train"]["steps_todo"]
    # smoke: 40 iterations of 4,096 env steps per seed; this cell now needs one seed's last iteration
    assert before - after == 2 * 40 * 4096 - 1 * 4096
