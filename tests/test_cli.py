"""The command line: examples in every --help, one-line errors with exit code 2, kill and resume."""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from asabench.cli import app

runner = CliRunner()
COMMANDS = ["train", "attack", "eval", "cross-evaluate", "ls", "show", "config", "tasks", "sweep", "report", "bench",
            "robustness"]
TINY = ["--set", "num_envs=8", "--set", "batch_size=8", "--set", "num_minibatches=2", "--set", "unroll_length=5",
        "--set", "num_updates_per_batch=2", "--set", "episode_length=40", "--set", "num_eval_envs=4",
        "--set", "num_evals=2", "--set", "policy_hidden_layer_sizes=16,16", "--set", "value_hidden_layer_sizes=16,16",
        "--set", "adversary_hidden_layer_sizes=16,16"]


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_help_with_examples(command):
    result = runner.invoke(app, [command, "--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0
    assert "Examples" in result.output and "asabench " + command.split()[0] in result.output
    assert "<bool>" not in result.output  # a flag takes no value: "--dry-run <bool>" invited "--dry-run true"


@pytest.mark.parametrize("command", COMMANDS)
def test_no_help_text_is_swallowed_as_rich_markup(command):
    # rich reads an unescaped "[default: ...]" as a markup tag and drops it, leaving "budget ."
    result = runner.invoke(app, [command, "--help"], env={"COLUMNS": "200"})
    text = " ".join(result.output.replace("│", " ").split())
    assert not re.search(r"\w [.,](\s|$)", text), text


def test_top_level_help_has_examples_and_names_every_command():
    result = runner.invoke(app, ["--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0 and "Examples" in result.output and "<bool>" not in result.output
    assert all(c in result.output for c in COMMANDS)


def test_version_names_the_package_and_the_code_version_results_record(monkeypatch):
    from asabench import __version__, provenance

    monkeypatch.setenv("ASABENCH_COMMIT", "abc1234")
    provenance.code_version.cache_clear()
    try:
        result = runner.invoke(app, ["--version"])
    finally:
        provenance.code_version.cache_clear()
    assert result.exit_code == 0 and result.output.strip() == f"asabench {__version__} (code abc1234)"


@pytest.mark.parametrize("args,expect", [
    (["train", "--env", "PendulumSwingUp"], "unknown task 'PendulumSwingUp' (did you mean PendulumSwingup?)"),
    (["train", "--method", "rarl"], "unknown method 'rarl'"),
    (["train", "--method", "asa", "--eta", "-0.1"], "budgets must lie in [0, 1]"),
    (["train", "--set", "num_env=3"], "unknown config key 'num_env'"),
    (["train", "--steps", "-5"], "--steps must be a positive number (got -5)"),
    (["train", "--steps", "inf"], "--steps must be a positive number (got inf)"),
    (["train", "--steps", "1e30"], "config key 'num_timesteps' is too large (got 1e+30; at most 1e+15)"),
    (["train", "--set", "num_envs=inf"], "config key 'num_envs' expects a whole number, got 'inf'"),
    (["train", "--set", "num_envs=16", "--set", "num_envs=32"],
     "--set num_envs=16 and --set num_envs=32 disagree; give one of them"),
    (["train", "--set", "policy_hidden_layer_sizes=32,,32"],
     "config key 'policy_hidden_layer_sizes' expects a comma-separated list of whole numbers, got '32,,32'"),
    # issue 44: the message shows the syntax that works, not the parser's ['abc']
    (["train", "--set", "policy_hidden_layer_sizes=abc"],
     "got 'abc' (e.g. policy_hidden_layer_sizes=256,256)"),
    (["train", "--time-limit", "nan"], "--time-limit must be a positive number of minutes (got nan)"),
    (["attack", "--victim", "x", "--attack", "action", "--eta", "0.1", "--steps", "nan"],
     "--steps must be a positive number (got nan)"),
    (["train", "--seeds", "4-1"], "--seeds expects"),
    (["show", "no-such-run"], "no run 'no-such-run'"),
    (["attack", "--victim", "nosuch", "--attack", "mad", "--kappa", "0.1"],
     "attack 'mad' is not learned (`asabench eval` runs it); learned attacks: action, obs, naive-hybrid, hybrid"),
    (["attack", "--victim", "x", "--attack", "fgsm", "--eta", "0.1"],
     "unknown attack 'fgsm'; learned attacks: action, obs, naive-hybrid, hybrid"),
    (["eval", "--run", "no-such-run"], "no training run 'no-such-run'"),
    (["eval", "--run", "x", "--attack", "fgsm"], "unknown attack 'fgsm'"),
    (["eval", "--run", "x", "--attack", "mad", "--target", "obs"],
     "--target only goes with --attack random (got --attack mad --target obs)"),
    (["sweep", "suites/none.toml"], "suite file 'suites/none.toml' does not exist"),
    (["report"], "no registry at"),
    (["ls", "--status", "done"], "unknown --status 'done'; valid: running, completed, failed, stale, paused"),
    (["ls", "--kind", "attacker"], "unknown --kind 'attacker'; valid: train, attack"),
    (["ls", "--task", "NoSuchTask"], "unknown task 'NoSuchTask'"),
    (["ls", "--limit", "0"], "--limit must be a positive number of rows"),
    (["train", "--method", "nr"], "method 'nr' perturbs actions, so it needs a positive budget eta"),
    (["train", "--method", "asa", "--eta", "0.1"], "needs a positive budget kappa"),
    (["train", "--method", "nr", "--eta", "0.1", "--set", "eta=0.2"], "--eta 0.1 and --set eta=0.2 disagree"),
    (["train", "--set", "frozen_protagonist=x"], "'frozen_protagonist' is set by `asabench attack`"),
    (["train", "--set", "clipping_epsilon=-1"], "clipping_epsilon must be in (0, 1]"),
    (["train", "--set", "matmul_precision=fast"], "not one of highest, high, default, float32"),
    (["train", "--set", "entropy_estimator=exact"], "entropy_estimator 'exact' is not one of gaussian, tanh"),
    (["train", "--set", "victim_action=greedy"], "victim_action 'greedy' is not one of sample, mean"),
    (["train", "--set", "victim_action=mean"], "victim_action applies only to attackers"),
    (["train", "--time-limit", "0"], "--time-limit must be a positive number of minutes (got 0)"),
    (["sweep", "suites/smoke.toml", "--time-limit", "-1"], "--time-limit must be a positive number of minutes (got -1)"),
    (["train", "--env", "CartpoleBalance", "--set", "impl=warp", "--no-progress"], "impl='warp' needs warp-lang installed and a GPU"),
    (["train", "--method", "nr", "--steps", "1e6", "--set", "num_timesteps=2e6", "--eta", "0.1"],
     "--steps 1e+06 and --set num_timesteps=2e6 disagree"),
    (["attack", "--victim", "x", "--attack", "hybrid", "--eta", "0.1", "--kappa", "0"],
     "learned attack 'hybrid' needs a positive kappa"),
    (["eval", "--run", "x", "--attack", "hybrid"], "learned attack 'hybrid' needs a positive eta (got 0)"),
    (["ls", "--method", "asappo"], "unknown method 'asappo' (did you mean asa?)"),
    (["sweep", "suites/smok.toml"], "suites live in suites/ (paper, quick, smoke, stability, stability-sum, stability-tanh)"),
    (["bench", "--tasks", "Nope", "--parts", "floor"], "unknown task 'Nope'"),
    (["bench", "--methods", "bogus", "--parts", "ours"], "unknown method 'bogus'"),
    (["bench", "--scale", "huge"], "unknown scale 'huge'; valid: paper, cpu"),
    (["train", "--set", "learning_rate=nan"], "config key 'learning_rate' must be a finite number (got nan)"),
    (["bench", "--grid-size", "-1", "--parts", "eval"], "--grid-size must be a positive integer (got -1)"),
    (["bench", "--grid-episodes", "0"], "--grid-episodes must be a positive integer (got 0)"),
    (["bench", "--seeds", "abc"], "--seeds takes comma-separated seed counts, e.g. 1,2,5 (got 'abc')"),
    (["bench", "--budget-s", "-1"], "the time budget must be a positive number of seconds (got -1.0)"),
    # every row's config is resolved before the first row: not a results file of traceback rows
    (["bench", "--scale", "cpu", "--tasks", "PendulumSwingup", "--parts", "floor", "--set", "num_envs=x"],
     "config key 'num_envs' expects a whole number, got 'x'"),
    (["bench", "--scale", "cpu", "--parts", ""], "valid: floor, brax, ours, seeds, eval, cache, interleaved"),
    (["ls", "--evals", "--kind", "attack"], "--kind and --status filter runs, not evaluations"),
    (["ls", "--evals", "--status", "completed"], "--kind and --status filter runs, not evaluations"),
    (["train", "--config", "tests"], "config file 'tests' is a directory"),
    (["eval", "--run", "x", "--attack", "none", "--attacker", "y"],
     "--attacker goes only with a learned attack (action, obs, naive-hybrid, hybrid), not 'none'"),
    (["eval", "--run", "x", "--attack", "co-trained", "--attacker", "y"], "--attacker goes only with a learned attack"),
    # the valid names are the attackers, not the protagonists
    (["eval", "--run", "x", "--attack", "hybrid", "--eta", "0.1", "--kappa", "0.1", "--attacker", "nope"],
     "no attacker run 'nope' in registry"),
    (["cross-evaluate", "--attack", ""], "--attack names no attack; valid attacks: none, random-obs"),
])
def test_bad_input_is_one_clear_line(args, expect, tmp_path):
    from asabench.registry import Registry

    Registry(tmp_path / "reg")  # an empty registry, for the commands that read one
    where = tmp_path / ("empty" if args[0] == "report" else "reg")
    extra = {"show": ["--results", str(where)], "eval": ["--results", str(where)], "report": ["--results", str(where)],
             "ls": ["--results", str(where)], "bench": ["--out", str(tmp_path / "bench")],
             "train": ["--results", str(where)], "attack": ["--results", str(where)]}.get(args[0], [])
    result = runner.invoke(app, args + extra, env={"COLUMNS": "300"})
    assert result.exit_code == 2, result.output
    text = " ".join(result.output.split())
    assert expect in text, text
    assert "Traceback" not in result.output
    assert not (tmp_path / "bench").exists()  # refused before any row ran or any file was written


@pytest.mark.parametrize("args", [["ls"], ["ls", "--evals"], ["show", "x"], ["eval", "--run", "x"],
                                  ["attack", "--victim", "x", "--attack", "hybrid", "--eta", "0.1", "--kappa", "0.1"],
                                  ["cross-evaluate", "--method", "ppo"], ["report"]])
def test_commands_that_read_the_registry_do_not_create_one_at_a_mistyped_path(args, tmp_path):
    typo = tmp_path / "reslts"
    result = runner.invoke(app, args + ["--results", str(typo)], env={"COLUMNS": "300"})
    assert result.exit_code == 2 and "no registry at" in " ".join(result.output.split()), result.output
    assert not typo.exists()


@pytest.mark.parametrize("args,expect", [
    (["show"], "error: Missing argument 'run_id'. (see asabench show --help)"),
    (["attack", "--config", "x"], "error: No such option: --config (see asabench attack --help)"),
    (["trian"], "error: No such command 'trian'. Did you mean 'train'? (see asabench --help)"),
    (["ls", "--limit", "many"], "error: Invalid value for '--limit'"),
])
def test_usage_errors_from_the_console_script_are_one_line_too(args, expect):
    # The console script (asabench.cli:main), not CliRunner: usage errors are raised before any
    # command runs, so only main() can keep them to one line.
    proc = subprocess.run([sys.executable, "-m", "asabench.cli", *args], capture_output=True, text=True,
                          env={**os.environ, "COLUMNS": "300"}, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip() and "Warning" not in ln and "warnings.warn" not in ln]
    assert len(lines) == 1 and lines[0].startswith(expect), proc.stderr
    assert "Traceback" not in proc.stderr and "╭" not in proc.stderr


def test_the_console_script_exits_0_for_help_and_2_with_no_command():
    def run(*args):
        return subprocess.run([sys.executable, "-m", "asabench.cli", *args], capture_output=True, text=True,
                              env={**os.environ, "COLUMNS": "200"}, timeout=120)

    helped = run("show", "--help")
    assert helped.returncode == 0 and "Examples" in helped.stdout
    bare = run()
    assert bare.returncode == 2 and "Commands" in bare.stdout + bare.stderr  # the help, as click gives it


def test_show_takes_the_prefix_one_configs_seeds_share(tmp_path):
    from asabench.registry import Registry

    reg = Registry(tmp_path)
    for run_id in ("t-ppo-aaaa-s0", "t-ppo-aaaa-s1", "t-ppo-aaaa-s10", "t-asa-bbbb-s0", "t-asa-cccc-s0"):
        reg.claim_run(run_id, kind="train", task="T", method=run_id.split("-")[1], eta=0.0, kappa=0.0,
                      seed=int(run_id.rsplit("-s", 1)[1]), config={}, code_version=None, packages=None, device=None,
                      num_timesteps=100)
    assert reg.resolve_group("t-ppo") == ["t-ppo-aaaa-s0", "t-ppo-aaaa-s1", "t-ppo-aaaa-s10"]  # seed order
    assert reg.resolve_group("t-asa-b") == ["t-asa-bbbb-s0"]
    result = runner.invoke(app, ["show", "t-ppo", "--results", str(tmp_path)], env={"COLUMNS": "300"})
    assert result.exit_code == 0, result.output
    assert "3 seeds of t-ppo-aaaa" in result.output and "t-ppo-aaaa-s10" in result.output
    result = runner.invoke(app, ["show", "t-asa", "--results", str(tmp_path)], env={"COLUMNS": "300"})
    text = " ".join(result.output.split())
    assert result.exit_code == 2 and "'t-asa' is ambiguous" in text and "2 runs of 2 configs" in text, text


def test_a_killed_run_reads_stale_and_times_read_as_dates(tmp_path):
    from asabench.registry import Registry

    reg = Registry(tmp_path)
    for seed in (0, 1):
        reg.claim_run(f"t-ppo-aaaa-s{seed}", kind="train", task="T", method="ppo", eta=0.0, kappa=0.0, seed=seed,
                      config={}, code_version=None, packages=None, device=None, num_timesteps=100)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # a pid of this host that no longer runs: the process that held s1 was killed
    import sqlite3

    with sqlite3.connect(tmp_path / "registry.sqlite") as conn:
        conn.execute("UPDATE runs SET pid = ? WHERE run_id = 't-ppo-aaaa-s1'", (dead.pid,))
    args = ["--results", str(tmp_path)]
    result = runner.invoke(app, ["ls", "--status", "stale"] + args, env={"COLUMNS": "300"})
    assert result.exit_code == 0, result.output
    header = next(ln for ln in result.output.splitlines() if ln.startswith("run id")).split()[2:]  # after "run id"
    rows = [dict(zip(["run id"] + header, ln.split())) for ln in result.output.splitlines() if ln.startswith("t-ppo-")]
    assert [(r["run id"], r["status"]) for r in rows] == [("t-ppo-aaaa-s1", "stale")], result.output
    result = runner.invoke(app, ["ls", "--status", "running"] + args, env={"COLUMNS": "300"})
    assert "t-ppo-aaaa-s0" in result.output and "t-ppo-aaaa-s1" not in result.output
    result = runner.invoke(app, ["show", "t-ppo-aaaa-s1"] + args, env={"COLUMNS": "300"})
    assert result.exit_code == 0, result.output
    assert "stale: its process is gone; rerun its `asabench train` command with --resume" in " ".join(result.output.split())
    assert " UTC" in result.output and time.strftime("%Y-", time.gmtime()) in result.output
    result = runner.invoke(app, ["ls", "--limit", "1"] + args, env={"COLUMNS": "300"})
    text = " ".join(result.output.split())
    assert "the newest 1 of 2, oldest first; --limit 2 shows all" in text and "t-ppo-aaaa-s0" not in text, text


def test_ls_keeps_run_ids_whole_on_a_narrow_terminal(tmp_path):
    from asabench.registry import Registry

    reg = Registry(tmp_path)
    run_id = "pendulumswingup-nhybrid-adb119024d-s10"
    reg.claim_run(run_id, kind="attack", task="PendulumSwingup", method="nhybrid", eta=0.25, kappa=0.25, seed=10,
                  config={}, code_version=None, packages=None, device=None, num_timesteps=100,
                  parent="pendulumswingup-ppo-49e4dcaeb9-s10")
    from asabench import cli

    old = cli.console
    cli.console = cli.Console(width=80, force_terminal=True, color_system=None)
    try:
        with cli.console.capture() as cap:
            result = runner.invoke(app, ["ls", "--results", str(tmp_path)])
    finally:
        cli.console = old
    assert result.exit_code == 0, result.output
    out = cap.get()
    assert run_id in out and "attack" in out and "nhybrid" in out and max(map(len, out.splitlines())) <= 80


def test_ls_and_show_name_an_attackers_attack(tmp_path):
    from asabench.registry import Registry

    reg = Registry(tmp_path)
    common = dict(task="PendulumSwingup", seed=0, config={}, code_version=None, packages=None, device=None,
                  num_timesteps=100)
    reg.claim_run("pendulumswingup-asa-aaaa-s0", kind="train", method="asa", eta=0.1, kappa=0.1, **common)
    reg.claim_run("pendulumswingup-asa-bbbb-s0", kind="attack", method="asa", eta=0.1, kappa=0.1,
                  parent="pendulumswingup-ppo-cccc-s0", **common)
    reg.claim_run("pendulumswingup-nhybrid-dddd-s0", kind="attack", method="nhybrid", eta=0.1, kappa=0.1,
                  parent="pendulumswingup-ppo-cccc-s0", **common)
    result = runner.invoke(app, ["ls", "--results", str(tmp_path)], env={"COLUMNS": "300"})
    assert result.exit_code == 0, result.output
    header = next(line for line in result.output.splitlines() if line.startswith("run id"))
    col = header.index("attack")
    shown = {line.split()[0]: line[col:].split()[0] for line in result.output.splitlines()
             if line.startswith("pendulumswingup-")}
    assert shown == {"pendulumswingup-asa-aaaa-s0": "-", "pendulumswingup-asa-bbbb-s0": "hybrid",
                     "pendulumswingup-nhybrid-dddd-s0": "naive-hybrid"}, result.output
    result = runner.invoke(app, ["show", "pendulumswingup-asa-bbbb-s0", "--results", str(tmp_path)],
                           env={"COLUMNS": "300"})
    assert result.exit_code == 0, result.output
    assert "the learned 'hybrid' attack (asa architecture) against pendulumswingup-ppo-cccc-s0" in result.output


def test_ls_lists_a_run_whose_stored_config_this_version_cannot_read(tmp_path):
    # A registry written by another version (a key since removed) still lists; whether its final
    # checkpoint is there cannot be told from such a config, so the status is shown as stored.
    from asabench.registry import Registry

    reg = Registry(tmp_path)
    reg.claim_run("pendulumswingup-ppo-aaaa-s0", kind="train", task="PendulumSwingup", method="ppo", eta=0.0,
                  kappa=0.0, seed=0, config={"env": "PendulumSwingup", "a_key_since_removed": 1}, code_version=None,
                  packages=None, device=None, num_timesteps=100)
    reg.complete_run("pendulumswingup-ppo-aaaa-s0", 100)
    result = runner.invoke(app, ["ls", "--results", str(tmp_path)], env={"COLUMNS": "300"})
    assert result.exit_code == 0, result.output
    row = next(line for line in result.output.splitlines() if line.startswith("pendulumswingup-ppo-aaaa-s0"))
    assert " completed " in row and "completed*" not in row, row


def test_eval_names_the_other_attackers_when_several_match(tmp_path):
    # Two hybrid attackers of one victim and budget, trained under different attack settings:
    # the newest is taken, and the line says which and what else could be.
    from asabench.registry import Registry

    reg = Registry(tmp_path)
    common = dict(task="PendulumSwingup", seed=0, config={}, code_version=None, packages=None, device=None,
                  num_timesteps=100, eta=0.1, kappa=0.1)
    reg.claim_run("pendulumswingup-ppo-cccc-s0", kind="train", method="ppo", **{**common, "eta": 0.0, "kappa": 0.0})
    for rid in ("pendulumswingup-asa-aaaa-s0", "pendulumswingup-asa-bbbb-s0"):
        reg.claim_run(rid, kind="attack", method="asa", parent="pendulumswingup-ppo-cccc-s0", **common)
        reg.complete_run(rid, 100)
        time.sleep(0.01)  # created times order them
    reg.complete_run("pendulumswingup-ppo-cccc-s0", 100)
    result = runner.invoke(app, ["eval", "--run", "pendulumswingup-ppo-cccc-s0", "--attack", "hybrid", "--eta", "0.1",
                                 "--kappa", "0.1", "--results", str(tmp_path)], env={"COLUMNS": "300"})
    text = " ".join(result.output.split())
    assert ("pendulumswingup-ppo-cccc-s0: 2 completed 'hybrid' attackers match; using the newest, "
            "pendulumswingup-asa-bbbb-s0 (--attacker names another: pendulumswingup-asa-aaaa-s0)") in text, text
    # (the fake runs have no checkpoints, so the evaluation itself is refused, in one line)
    assert result.exit_code == 2 and "no complete checkpoint" in text, text


def test_config_file_values_are_kept_unless_an_option_names_them(tmp_path):
    cfg = tmp_path / "nr.toml"
    cfg.write_text('env = "CartpoleBalance"\nmethod = "nr"\neta = 0.1\nnum_envs = 64\n')
    result = runner.invoke(app, ["config", "--config", str(cfg)], env={"COLUMNS": "300"})
    assert result.exit_code == 0, result.output
    assert "config for CartpoleBalance / nr" in result.output
    cells = [[c.strip() for c in line.split("│")[1:3]] for line in result.output.splitlines() if "│" in line]
    rows = {k: v for k, v in cells if k in ("eta", "num_envs", "method")}
    assert rows == {"method": "nr", "eta": "0.1", "num_envs": "64"}, rows
    assert "[attack.train]" in result.output  # a key's doc that quotes a TOML table is printed as written
    result = runner.invoke(app, ["config", "--config", str(cfg), "--method", "ppo"], env={"COLUMNS": "300"})
    assert result.exit_code == 2 and "'ppo' does not perturb actions" in " ".join(result.output.split())
    # train resolves the same way: the file's method (nr) meets an observation budget it cannot use
    result = runner.invoke(app, ["train", "--config", str(cfg), "--kappa", "0.1", "--results", str(tmp_path / "r")])
    assert result.exit_code == 2 and "method 'nr' does not perturb observations" in " ".join(result.output.split())
    assert not (tmp_path / "r").exists()  # refused before a registry was made


def test_error_text_in_square_brackets_is_printed(tmp_path):
    suite = tmp_path / "s.toml"
    suite.write_text("[suite]\nbogus = 1\n")
    result = runner.invoke(app, ["sweep", str(suite), "--dry-run"], env={"COLUMNS": "300"})
    assert result.exit_code == 2 and "[suite]" in result.output, result.output


def test_only_completed_runs_are_evaluated(tmp_path):
    from asabench.registry import Registry

    reg = Registry(tmp_path)
    reg.claim_run("t-ppo-aaaa-s0", kind="train", task="PendulumSwingup", method="ppo", eta=0.0, kappa=0.0, seed=0,
                  config={}, code_version=None, packages=None, device=None, num_timesteps=100)
    reg.fail_run("t-ppo-aaaa-s0", "paused at a checkpoint by --time-limit")
    result = runner.invoke(app, ["eval", "--run", "t-ppo-aaaa-s0", "--results", str(tmp_path)], env={"COLUMNS": "300"})
    text = " ".join(result.output.split())
    assert result.exit_code == 2 and "run t-ppo-aaaa-s0 is paused, not completed" in text, text
    assert reg.find_evaluations() == []


def test_ls_evals_shows_how_many_episodes_diverged(tmp_path):
    from asabench.registry import Registry

    reg = Registry(tmp_path)
    reg.claim_run("t-ppo-aaaa-s0", kind="train", task="PendulumSwingup", method="ppo", eta=0.0, kappa=0.0, seed=0,
                  config={}, code_version=None, packages=None, device=None, num_timesteps=100)
    spec = dict(run_id="t-ppo-aaaa-s0", attack="none", episodes=3, deterministic=True, backend="mjx")
    reg.put_evaluation({**spec, "returns": [1.0, 2.0, 3.0], "diverged": 2})
    reg.put_evaluation({**spec, "mass_scale": 2.0, "returns": [4.0, 5.0, 6.0]})  # stored uncounted
    result = runner.invoke(app, ["ls", "--evals", "--results", str(tmp_path)], env={"COLUMNS": "250"})
    assert result.exit_code == 0, result.output
    header = next(line for line in result.output.splitlines() if "diverged" in line)
    col = header.index("diverged")
    shown = [line[col:col + 8].strip() for line in result.output.splitlines() if line.startswith("t-ppo-aaaa-s0")]
    assert shown == ["2", "-"], result.output
    shown = runner.invoke(app, ["show", "t-ppo-aaaa-s0", "--results", str(tmp_path)], env={"COLUMNS": "250"})
    assert shown.exit_code == 0 and "(3 episodes), 2 diverged" in shown.output, shown.output


@pytest.mark.parametrize("body,expect", [
    ("[train]\nnum_envs = 4\n[trian]\nnum_envs = 8\n", "has 'trian' outside its [train] section"),
    ("num_envz = 3\n[train]\nnum_envs = 4\n", "has 'num_envz' outside its [train] section"),
    ("num_envs = 4\n[trian]\nnum_envs = 8\n", "has a table [trian] (did you mean train?); a config file holds keys"),
    ("[train]\nnum_envs = 4\n[train.CheetahRun]\nnum_envs = 8\n", "has a table [train.CheetahRun]: a suite's per-task"),
])
def test_keys_beside_the_train_section_are_refused_not_ignored(body, expect, tmp_path):
    f = tmp_path / "c.toml"
    f.write_text(body)
    result = runner.invoke(app, ["config", "--config", str(f)], env={"COLUMNS": "300"})
    text = " ".join(result.output.split())
    assert result.exit_code == 2 and expect in text, text


def test_a_suite_file_is_a_config_file_for_its_train_table():
    result = runner.invoke(app, ["config", "--config", "suites/smoke.toml", "--env", "CartpoleBalance"],
                           env={"COLUMNS": "300"})
    assert result.exit_code == 0, result.output
    assert re.search(r"│ num_envs\s+│ 32\s+│", result.output), result.output


def test_config_takes_the_budgets_its_own_error_asks_for():
    refused = runner.invoke(app, ["config", "--method", "nr"], env={"COLUMNS": "300"})
    assert refused.exit_code == 2 and "(e.g. --eta 0.05)" in refused.output
    shown = runner.invoke(app, ["config", "--method", "nr", "--eta", "0.05"], env={"COLUMNS": "300"})
    assert shown.exit_code == 0, shown.output
    assert re.search(r"│ eta\s+│ 0\.05\s+│", shown.output), shown.output


def test_a_config_file_that_is_not_utf8_is_one_clear_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"\xff\xfe[train]\n")
    result = runner.invoke(app, ["train", "--config", str(bad), "--results", str(tmp_path / "r")], env={"COLUMNS": "300"})
    text = " ".join(result.output.split())
    assert result.exit_code == 2 and "is not UTF-8 text (byte 0)" in text and "Traceback" not in text, text


def _registry_with_one_run(root):
    from asabench.registry import Registry

    reg = Registry(root)
    cfg = {"env": "PendulumSwingup", "method": "ppo", "seed": 0}
    reg.claim_run("pendulumswingup-ppo-s0-test", kind="train", task="PendulumSwingup", method="ppo", eta=0.0,
                  kappa=0.0, seed=0, config=cfg, code_version="test", packages={}, device="cpu:test",
                  num_timesteps=100)
    reg.complete_run("pendulumswingup-ppo-s0-test", 100)
    return reg


def test_report_on_an_empty_registry_is_an_error_not_a_report_of_dashes(tmp_path):
    from asabench.registry import Registry

    Registry(tmp_path / "reg")
    result = runner.invoke(app, ["report", "--results", str(tmp_path / "reg"), "--out", str(tmp_path / "rep")],
                           env={"COLUMNS": "300"})
    text = " ".join(result.output.split())
    assert result.exit_code == 2 and "holds no runs and no evaluations yet" in text and "Traceback" not in text, text
    assert not (tmp_path / "rep").exists()
    # One run is enough to report on (its learning curve, and the tables' missing cells).
    _registry_with_one_run(tmp_path / "reg")
    result = runner.invoke(app, ["report", "--results", str(tmp_path / "reg"), "--out", str(tmp_path / "rep")],
                           env={"COLUMNS": "300"})
    assert result.exit_code == 0 and (tmp_path / "rep" / "index.html").is_file(), result.output
    # With a suite, the report says how much of it the registry holds: none of it here, so the
    # suite is likely not the one that filled the registry, and the gaps are not work left to do.
    suite = Path(__file__).resolve().parents[1] / "suites" / "smoke.toml"
    result = runner.invoke(app, ["report", "--results", str(tmp_path / "reg"), "--out", str(tmp_path / "rep"),
                                 "--suite", str(suite)], env={"COLUMNS": "300"})
    text = " ".join(result.output.split())
    assert result.exit_code == 0 and "suite smoke: the registry holds train 0/" in text, text
    assert "none of suite smoke's runs or evaluations are in" in text, text
    assert "Of this suite, the registry holds: train 0/" in (tmp_path / "rep" / "index.md").read_text()


def test_report_refuses_a_file_as_its_output_directory(tmp_path):
    _registry_with_one_run(tmp_path / "reg")
    taken = tmp_path / "notes.txt"
    taken.write_text("keep me")
    result = runner.invoke(app, ["report", "--results", str(tmp_path / "reg"), "--out", str(taken)],
                           env={"COLUMNS": "300"})
    text = " ".join(result.output.split())
    assert result.exit_code == 2 and "is a file; the report needs a directory" in text, text
    assert taken.read_text() == "keep me"
    # A directory that cannot be made (under a file here; elsewhere one without write permission).
    result = runner.invoke(app, ["report", "--results", str(tmp_path / "reg"), "--out", str(taken / "report")],
                           env={"COLUMNS": "300"})
    text = " ".join(result.output.split())
    assert result.exit_code == 2 and f"cannot create the report directory {taken / 'report'}: Not a directory" in text, text
    assert taken.read_text() == "keep me"


@pytest.mark.parametrize("args,expect", [
    (["--attack", "random-action", "--budgets", "1.5"], "budget eta=1.5 is out of range"),
    (["--attack", "random-action", "--budgets", "nan"], "--budgets must be non-negative finite numbers"),
    (["--attack", "action", "--budgets", "0"], "learned attack 'action' needs a positive eta (got 0)"),
    (["--attack", "random-obs", "--episodes", "0"], "--episodes must be positive (got 0)"),
    (["--attack", "none", "--mass-scales", "9"], "a mass scale must lie in"),
    (["--attack", "random-hybrid", "--budgets", ""], "--budgets names no budget"),
    (["--attack", "action", "--train-attackers", "--attack-steps", "-5"],
     "--attack-steps must be a positive number (got -5)"),
])
def test_cross_evaluate_refuses_bad_cells_even_in_a_dry_run(args, expect, tmp_path):
    from asabench.registry import Registry

    reg = Registry(tmp_path)
    reg.claim_run("t-ppo-aaaa-s0", kind="train", task="PendulumSwingup", method="ppo", eta=0.0, kappa=0.0, seed=0,
                  config={}, code_version=None, packages=None, device=None, num_timesteps=100)
    reg.complete_run("t-ppo-aaaa-s0", 100)
    result = runner.invoke(app, ["cross-evaluate", "--dry-run", *args, "--results", str(tmp_path)],
                           env={"COLUMNS": "300"})
    text = " ".join(result.output.split())
    assert result.exit_code == 2 and expect in text and "Traceback" not in text, text
    assert reg.find_evaluations() == []


def test_corrupt_registry_is_one_clear_line(tmp_path):
    (tmp_path / "registry.sqlite").write_bytes(b"this is not a database" * 100)
    result = runner.invoke(app, ["ls", "--results", str(tmp_path)], env={"COLUMNS": "300"})
    assert result.exit_code == 2 and "registry" in result.output and "Traceback" not in result.output
    assert (tmp_path / "registry.sqlite").read_bytes().startswith(b"this is not")  # nothing overwritten


def _cli(*args, results, timeout=600):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run([sys.executable, "-m", "asabench.cli", *args, "--results", str(results)],
                          capture_output=True, text=True, timeout=timeout, env=env)


def _train_until_a_new_checkpoint(args, results):
    """A training process, returned once it has put a checkpoint on disk and is still running."""
    pattern = "runs/*/checkpoints/*/description.json"
    before = set(results.glob(pattern))
    proc = subprocess.Popen([sys.executable, "-m", "asabench.cli", *args, "--results", str(results)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})  # its lines survive a SIGKILL
    deadline = time.time() + 300
    while time.time() < deadline and not set(results.glob(pattern)) - before:
        time.sleep(0.5)
    assert proc.poll() is None, "training ended before it could be stopped"
    return proc


@pytest.mark.slow
def test_stopped_training_and_evaluation_leave_a_consistent_resumable_registry(tmp_path):
    # One training run, stopped twice: by SIGTERM, then (resumed) by SIGKILL, then resumed to the end.
    from asabench.registry import Registry

    results = tmp_path / "results"
    # 40 iterations, each checkpointed: enough left after a checkpoint to be stopped (about 30 s
    # of checkpoints against a 0.5 s poll), few enough that the resumed run costs CI seconds.
    args = ["train", "--env", "CartpoleBalance", "--method", "nr", "--eta", "0.1", "--steps", "3200",
            "--set", "checkpoint_every=1", "--no-progress", *TINY]

    # A scheduler's kill or `timeout` sends SIGTERM: the run must read "paused" (stopped on
    # purpose, at a checkpoint), not "stale".
    proc = _train_until_a_new_checkpoint(args, results)
    os.kill(proc.pid, signal.SIGTERM)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130, out
    assert "interrupted" in out and "Traceback" not in out
    reg = Registry(results)
    assert reg.integrity_check() == "ok"
    (run,) = reg.find_runs()
    assert reg.shown_status(run) == "paused", run  # stored as failed with the interrupted message

    # SIGKILL leaves no chance to write anything: the row still reads running, and its dead
    # process makes it stale, which the next claim resumes.
    proc = _train_until_a_new_checkpoint([*args, "--resume"], results)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert "resuming" in proc.stdout.read()
    assert reg.integrity_check() == "ok"
    (run,) = reg.find_runs()
    assert run["status"] == "running" and reg.shown_status(run) == "stale"
    done = _cli(*args, "--resume", results=results)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "resuming" in done.stdout and reg.get_run(run["run_id"])["status"] == "completed"
    assert "nothing stored" not in done.stdout

    # Kill a cross-evaluation once it has begun writing. Its 7 cells run as one batch and each row
    # is its own transaction, so the kill lands before, between or after the row writes: in every
    # case what was written is whole, and a rerun fills the rest.
    ev = ["cross-evaluate", "--attack", "none", "--mass-scales", "0.25,0.5,1.5,2", "--damping-scales",
          "0.5,2", "--episodes", "3"]
    proc = subprocess.Popen([sys.executable, "-m", "asabench.cli", *ev, "--results", str(results)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 300  # its own: the resumed training above may have used up the first
    while time.time() < deadline and proc.poll() is None and not reg.find_evaluations():
        time.sleep(0.05)
    assert proc.poll() in (None, 0), proc.stdout.read()  # still running, or done: not crashed
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert reg.integrity_check() == "ok"
    partial = reg.find_evaluations()
    assert all(len(e["returns"]) == 3 for e in partial)
    again = _cli(*ev, results=results)
    assert again.returncode == 0, again.stdout + again.stderr
    full = reg.find_evaluations()
    assert len(full) == 1 + 4 + 2  # nominal, 4 mass scales, 2 damping scales
    assert len({e["eval_id"] for e in full}) == len(full)


def test_resume_with_nothing_stored_says_it_starts_from_step_0(tmp_path, monkeypatch):
    from asabench import runner as runner_mod

    calls = []
    def train(cfg, seeds, reg, **kw):  # the banner comes once the seeds are claimed (runner.train calls it)
        kw["on_claimed"]()
        calls.append((seeds, kw["resume"]))
        return []

    monkeypatch.setattr(runner_mod, "train", train)
    result = runner.invoke(app, ["train", "--env", "CartpoleBalance", "--seeds", "0-1", "--resume", *TINY,
                                 "--results", str(tmp_path)], env={"COLUMNS": "300"})
    text = " ".join(result.output.split())
    assert result.exit_code == 0 and calls == [([0, 1], True)], text
    assert re.search(r"--resume: nothing stored for cartpolebalance-ppo-\w+-s0, cartpolebalance-ppo-\w+-s1 "
                     r"\(this exact config\), so it starts from step 0", text), text


def test_show_lists_who_trained_which_steps_and_the_last_diagnostics(tmp_path):
    from asabench.registry import Registry

    reg = Registry(tmp_path)
    kw = dict(kind="train", task="T", method="asa", eta=0.1, kappa=0.1, seed=0, config={}, packages=None,
              num_timesteps=100)
    reg.claim_run("t-asa-aaaa-s0", code_version="v1", device="gpu:NVIDIA H100 x1", **kw)
    reg.restart_segment("t-asa-aaaa-s0", 0, [0, 1, 2])
    reg.heartbeat("t-asa-aaaa-s0", 40)
    reg.fail_run("t-asa-aaaa-s0", "paused")
    reg.claim_run("t-asa-aaaa-s0", code_version="v2", device="gpu:NVIDIA H200 x1", **kw)
    reg.add_curve("t-asa-aaaa-s0", "adversary/entropy", [(20, 2.5), (60, 1.25)])
    result = runner.invoke(app, ["show", "t-asa-aaaa-s0", "--results", str(tmp_path)], env={"COLUMNS": "300"})
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert "trained from step 0: code v1, gpu:NVIDIA H100 x1, host " in text
    assert "in one program with seeds 0,1,2" in text
    # the second claim has not trained yet, so it has no group to name
    assert re.search(r"trained from step 40: code v2, gpu:NVIDIA H200 x1, host \S+ seed group not recorded", text), text
    assert "adversary/entropy 1.25" in text


def test_runs_stored_before_the_budget_check_still_load():
    from asabench import config

    old = config.from_dict({**config.TrainConfig().to_dict(), "method": "nr", "eta": 0.0})  # as stored by 0.1.0
    assert old.method == "nr" and old.eta == 0.0
    with pytest.raises(config.ConfigError, match="positive budget eta"):
        config.resolve({"method": "nr"})  # a new run of it is refused


def test_a_sweep_whose_tasks_failed_exits_non_zero(tmp_path, monkeypatch):
    # Ray's workers carry on past a failed task and count it in the summary; the command must
    # still fail, or a script chaining `sweep && report` reports a half-done grid as done.
    from asabench import suites

    calls = []

    def fake_sweep(spec, registry, **kw):
        calls.append(kw["launcher"])
        return {"train": {"tasks": 2, "done": 2, "failed": 0}, "eval": {"tasks": 3, "done": 2, "failed": 1}}

    monkeypatch.setattr(suites, "sweep", fake_sweep)
    result = runner.invoke(app, ["sweep", "suites/smoke.toml", "--results", str(tmp_path), "--launcher", "ray"],
                           env={"COLUMNS": "300"})
    assert calls == ["ray"]
    assert result.exit_code == 1, result.output
    assert "1 sweep task(s) failed" in " ".join(result.output.split())
    monkeypatch.setattr(suites, "sweep", lambda spec, registry, **kw: {"train": {"cells": 1, "todo": 0}})
    assert runner.invoke(app, ["sweep", "suites/smoke.toml", "--results", str(tmp_path)]).exit_code == 0


def test_co_trained_eval_defaults_to_the_runs_own_training_budget(tmp_path, monkeypatch):
    """`eval --attack co-trained` alone evaluates the game the run was trained in; a budget given
    overrides only its own channel; a run with no learned adversary is refused by name."""
    import asabench.evaluation as evaluation
    from asabench.attacks import AttackError
    from asabench.registry import Registry

    reg = Registry(tmp_path)
    for run_id, method, eta, kappa in (("t-asa-aaaa-s0", "asa", 0.1, 0.05), ("t-nr-bbbb-s0", "nr", 0.2, 0.0),
                                        ("t-ppo-cccc-s0", "ppo", 0.0, 0.0)):
        reg.claim_run(run_id, kind="train", task="PendulumSwingup", method=method, eta=eta, kappa=kappa, seed=0,
                      config={}, code_version=None, packages=None, device=None, num_timesteps=100)
        reg.complete_run(run_id, 100)
    seen = []

    def fake_evaluate(registry, cells, **kw):
        seen.append([(c.run_id, c.attack, c.eta, c.kappa) for c in cells])
        raise AttackError("stopped before evaluating")  # the cells are what is under test

    monkeypatch.setattr(evaluation, "evaluate_cells", fake_evaluate)

    def cells(*extra):
        result = runner.invoke(app, ["eval", "--attack", "co-trained", "--results", str(tmp_path), *extra],
                               env={"COLUMNS": "300"})
        text = " ".join(result.output.split())
        assert result.exit_code == 2 and "Traceback" not in result.output, result.output
        return text

    assert "stopped before evaluating" in cells("--run", "t-asa-aaaa-s0", "--run", "t-nr-bbbb-s0")
    assert seen.pop() == [("t-asa-aaaa-s0", "co-trained", 0.1, 0.05), ("t-nr-bbbb-s0", "co-trained", 0.2, 0.0)]
    cells("--run", "t-asa-aaaa-s0", "--eta", "0.25")
    assert seen.pop() == [("t-asa-aaaa-s0", "co-trained", 0.25, 0.05)]
    text = cells("--run", "t-nr-bbbb-s0", "--eta", "0", "--kappa", "0")
    assert "perturbs nothing" in text and not seen, text
    text = cells("--run", "t-ppo-cccc-s0")
    assert "run t-ppo-cccc-s0 (ppo) has no learned adversary" in text and "nr, atla, nhybrid, asa" in text, text
    assert not seen and reg.find_evaluations() == []


@pytest.mark.parametrize("args", [["ls"], ["train", "--no-progress"], ["sweep", "suites/smoke.toml", "--dry-run"]])
def test_a_results_path_that_is_a_file_is_refused_and_kept(args, tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("not a registry")
    result = runner.invoke(app, args + ["--results", str(afile)], env={"COLUMNS": "300"})
    assert result.exit_code == 2, result.output
    assert f"--results {afile} is a file" in " ".join(result.output.split())
    assert afile.read_text() == "not a registry"


def test_sweep_refuses_an_unknown_launcher_before_making_a_registry(tmp_path):
    where = tmp_path / "regz"
    for extra in ([], ["--dry-run"]):
        result = runner.invoke(app, ["sweep", "suites/smoke.toml", "--launcher", "zz", "--results", str(where), *extra],
                               env={"COLUMNS": "300"})
        assert result.exit_code == 2 and "unknown launcher 'zz'; valid launchers: local, ray" in result.output
        assert not where.exists() and "plan" not in result.output.lower()


def test_bench_refuses_a_file_as_its_output_directory_before_any_row(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("keep")
    t0 = time.monotonic()
    result = runner.invoke(app, ["bench", "--scale", "cpu", "--tasks", "PendulumSwingup", "--parts", "floor",
                                 "--out", str(afile)], env={"COLUMNS": "300"})
    assert result.exit_code == 2, result.output
    assert f"--out {afile} cannot hold the results files" in " ".join(result.output.split())
    assert afile.read_text() == "keep" and time.monotonic() - t0 < 30  # no row was timed


def test_an_attackers_budget_comes_from_its_flags_not_set(tiny):
    # --set eta=0.5 would skip the budget check that --eta gets, and name another attacker
    from asabench.attacks import AttackError
    from asabench.attacks.learned import attacker_config

    victim = tiny(method="ppo")
    for key in ("eta", "kappa"):
        with pytest.raises(AttackError, match=f"config key '{key}' of an attacker is its budget: set it with --{key}"):
            attacker_config(victim, "hybrid", 0.1, 0.1, None, {key: 0.5})
    assert attacker_config(victim, "hybrid", 0.1, 0.1, None, {"num_envs": 16}).eta == 0.1


def test_a_lost_final_policy_is_retrained_by_the_command_that_trained_it():
    from asabench import checkpoint, runner
    from asabench.cli import FINAL_GONE_NOTE

    corrupt = checkpoint.CheckpointError("checkpoint x/00000040/policy is corrupt; remove x/00000040 to resume")
    for kind, command in (("train", "train --force"), ("attack", "attack --force")):
        run = {"run_id": f"t-{kind}-s0", "kind": kind, "status": "completed"}
        assert str(runner._for_completed(corrupt, run)).endswith(f"final policy, so retrain the run ({command})")
    assert "attack --force" in FINAL_GONE_NOTE and "train --force" in FINAL_GONE_NOTE


def test_an_attackers_victim_acts_with_its_mean_only_when_asked(tiny):
    from asabench import trainer
    from asabench.attacks.learned import attacker_config

    victim = tiny(method="ppo")
    assert not trainer.Trainer(victim).game.protagonist_mean
    assert not trainer.Trainer(attacker_config(victim, "hybrid", 0.1, 0.1, None)).game.protagonist_mean
    mean = attacker_config(victim, "hybrid", 0.1, 0.1, None, {"victim_action": "mean"})
    assert mean.victim_action == "mean" and trainer.Trainer(mean).game.protagonist_mean
    assert mean.hash() != attacker_config(victim, "hybrid", 0.1, 0.1, None).hash()  # another attacker's id


def test_an_interrupt_says_how_each_command_carries_on(capsys):
    # Only train takes --resume; a sweep told to "rerun with --resume" got "No such option".
    import typer

    from asabench.cli import command

    def train():
        raise KeyboardInterrupt

    def sweep():
        raise KeyboardInterrupt

    for fn, expect in ((train, "rerun with --resume to continue"), (sweep, "rerun the same command to continue")):
        with pytest.raises(typer.Exit) as stop:
            command(fn)()
        assert stop.value.exit_code == 130
        err = " ".join(capsys.readouterr().err.split())
        assert err == f"interrupted: completed work is in the registry; {expect}", err


def test_tasks_lists_every_task_without_importing_playground():
    # Importing Playground (and MJX) costs seconds; listing names must not pay it.
    from asabench.tasks import KNOWN_TASKS

    code = ("import sys; from typer.testing import CliRunner; from asabench.cli import app; "
            "r = CliRunner().invoke(app, ['tasks'], terminal_width=400); print(r.exit_code); print(r.output); "
            "print('playground imported' if 'mujoco_playground' in sys.modules else 'playground not imported')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).parent.parent).stdout
    assert out.splitlines()[0] == "0", out
    assert out.rstrip().endswith("playground not imported"), out
    listed = next(line for line in out.splitlines() if line.startswith("all tasks: "))
    assert listed.removeprefix("all tasks: ").split(", ") == list(KNOWN_TASKS)
