"""Issue 44's reliability defects, each with a test that fails without its fix."""

import json

from typer.testing import CliRunner

from asabench import runner as runner_mod
from asabench.cli import app
from asabench.evaluation import require_completed
from asabench.registry import Registry, RegistryError

cli = CliRunner()


def test_a_zero_byte_registry_beside_run_folders_is_refused_not_reinitialised(tmp_path):
    reg = Registry(tmp_path)
    run = reg.run_dir("pendulumswingup-ppo-abc-s0")
    run.mkdir(parents=True)
    (run / "description.json").write_text(json.dumps({"task": "PendulumSwingup"}))
    reg.db_path.write_bytes(b"")  # truncated
    try:
        Registry(tmp_path)
        raise AssertionError("an emptied index was opened as a new one")
    except RegistryError as e:
        assert "empty (0 bytes)" in str(e) and "1 run folder(s)" in str(e)
    assert reg.db_path.stat().st_size == 0  # nothing written over it
    result = cli.invoke(app, ["ls", "--results", str(tmp_path)], env={"COLUMNS": "300"})
    assert result.exit_code == 2 and "empty (0 bytes)" in " ".join(result.output.split()), result.output
    assert reg.db_path.stat().st_size == 0
    # with no run folders an empty file is just a registry not yet written: it is initialised
    (tmp_path / "fresh").mkdir()
    (tmp_path / "fresh" / "registry.sqlite").write_bytes(b"")
    assert Registry(tmp_path / "fresh").find_runs() == []


def test_a_live_run_is_not_told_to_resume():
    row = {"run_id": "x-s0", "status": "running", "pid": 4242, "host": "node7"}
    try:
        require_completed(row)
        raise AssertionError("a running run passed")
    except Exception as e:
        assert "being trained by pid 4242 on host node7" in str(e) and "--resume" not in str(e), str(e)


def test_a_busy_train_prints_one_line_not_the_banner_first(tmp_path, tiny):
    reg = Registry(tmp_path)
    cfg = tiny(method="ppo")
    held = runner_mod.run_ids(cfg, [0])[0]
    assert runner_mod._claim(reg, cfg, 0, held, None, False) == "new"  # this live process holds it
    args = ["train", "--results", str(tmp_path), "--seeds", "0"]
    for key, value in cfg.to_dict().items():
        if key in ("env", "method", "num_envs", "batch_size", "num_minibatches", "unroll_length",
                   "num_updates_per_batch", "episode_length", "num_eval_envs", "num_evals", "checkpoint_every",
                   "num_timesteps"):
            args += ["--set", f"{key}={value}"]
    result = cli.invoke(app, args + ["--set", "policy_hidden_layer_sizes=16,16", "--set",
                                     "value_hidden_layer_sizes=16,16", "--set", "adversary_hidden_layer_sizes=16,16"],
                        env={"COLUMNS": "300"})
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert result.exit_code == 2, result.output
    assert len(lines) == 1 and "is running under pid" in lines[0], result.output
