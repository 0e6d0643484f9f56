"""The Ray launcher: a tiny suite end to end on a local Ray instance, with a worker killed mid-task."""

import importlib.util
import sys
from pathlib import Path

import pytest

import conftest
from asabench import suites
from asabench.registry import Registry

HAS_RAY = importlib.util.find_spec("ray") is not None


def _toml_value(v):
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(v)


def tiny_suite(path: Path) -> Path:
    """PPO and NR at one budget on Pendulum, 2 seeds, hybrid attackers, tiny networks and budgets."""
    train = {k: v for k, v in conftest.TINY.items() if k != "env"}
    train["num_timesteps"] = 4 * 8 * 2 * 5 * 4  # 4 iterations, checkpoints at 2 and 4
    lines = ["[suite]", 'name = "ray-tiny"', 'tasks = ["PendulumSwingup"]', 'seeds = "0-1"', "budgets = [0.1]",
             "table_budget = { PendulumSwingup = 0.1 }", "", "[train]"]
    lines += [f"{k} = {_toml_value(v)}" for k, v in train.items()]
    lines += ["", "[methods]", 'ppo = "clean"', 'nr = "table"', "",
              "[attack]", "steps = 640", 'kinds = ["hybrid"]', "fig6 = []", "fig5 = false", "",
              "[eval]", "episodes = 2", "mass_scales = []", "damping_scales = []", "whitebox = []", "dm_control = false"]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_missing_ray_is_a_one_line_error(monkeypatch, tmp_path):
    from asabench import launch

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    suite = suites.load_suite(tiny_suite(tmp_path / "tiny.toml"))
    with pytest.raises(suites.SuiteError, match=r"pip install asabench\[ray\]"):
        launch.ray_sweep(suite, Registry(tmp_path / "results"))


@pytest.mark.slow
@pytest.mark.skipif(not HAS_RAY, reason="ray is not installed (pip install asabench[ray])")
def test_ray_sweep_survives_a_killed_worker(monkeypatch, tmp_path):
    import ray

    from asabench import launch

    assert not ray.is_initialized()
    # Workers of the local instance inherit the driver's environment: share the tests' compile cache.
    monkeypatch.setenv("ASABENCH_JAX_CACHE", conftest._CACHE)
    suite = suites.load_suite(tiny_suite(tmp_path / "tiny.toml"))
    registry = Registry(tmp_path / "results")
    plan = suites.sweep(suite, registry, launcher="ray", dry_run=True, log=lambda *_: None)
    local = suites.sweep(suite, registry, dry_run=True, progress=False, log=lambda *_: None)
    assert plan["train"] == local["train"] and (plan["train"]["cells"], plan["train"]["todo"]) == (2, 2)
    assert plan["attack"] == local["attack"] and (plan["attack"]["groups"], plan["attack"]["todo"]) == (2, 2)
    assert plan["train"]["steps_todo"] > 0 and plan["attack"]["steps_todo"] > 0

    marker = tmp_path / "killed"
    lines = []
    summary = launch.ray_sweep(suite, registry, log=lines.append, num_cpus=2, _fault_marker=str(marker))
    assert not ray.is_initialized(), "the launcher shuts down the instance it started"
    text = "\n".join(map(str, lines))
    print(text)

    # One training attempt was SIGKILLed after its first checkpoint; Ray ran it again, and the
    # retry resumed from that checkpoint in a fresh worker.
    assert marker.exists(), text
    killed_pid = int(marker.read_text().split()[1])
    resumed = [r for r in summary["train"]["results"] if r["resumed"]]
    assert len(resumed) == 1 and resumed[0]["pid"] != killed_pid, summary["train"]["results"]
    for stage in ("train", "attack", "eval"):
        assert summary[stage]["failed"] == 0, text
        assert summary[stage]["done"] == summary[stage]["tasks"] > 0, text
    assert summary["train"]["completed"] == 2 and summary["attack"]["completed"] == 2

    # Every run completed exactly once: 2 cells x 2 seeds protagonists, 2 groups x 2 seeds attackers.
    runs = registry.runs_frame()
    assert len(runs) == 8 and runs["run_id"].is_unique
    assert set(runs["status"]) == {"completed"}, runs[["run_id", "status", "message"]]
    assert sorted(runs["kind"].value_counts().items()) == [("attack", 4), ("train", 4)]
    assert (runs["steps_done"] == runs["num_timesteps"]).all()
    # Evaluations: per protagonist clean + hybrid attacker (4 x 2), and NR's co-trained adversary (2).
    evals = registry.evaluations_frame()
    assert len(evals) == 10 and evals["eval_id"].is_unique
    assert summary["eval"]["completed"] == summary["eval"]["cells"] == 10 and summary["eval"]["waiting"] == 0
    assert registry.integrity_check() == "ok"

    # A second sweep finds nothing to do.
    again = suites.sweep(suite, registry, launcher="ray", dry_run=True, log=lambda *_: None)
    assert again["train"]["todo"] == again["attack"]["todo"] == again["eval"]["todo"] == 0


def _claim(registry, run_id):
    return registry.claim_run(run_id, kind="train", task="PendulumSwingup", method="ppo", eta=0.0, kappa=0.0, seed=0,
                              config={"x": run_id}, code_version=None, packages={}, device=None, num_timesteps=10)


@pytest.mark.skipif(not HAS_RAY, reason="ray is not installed (pip install asabench[ray])")
def test_busy_group_releases_its_own_claims_and_waits(monkeypatch, tmp_path):
    """A group whose second run is held by a live process frees the first run it claimed, waits,
    and claims both once the holder is done (a task retried while a dead worker looks alive)."""
    import os

    from asabench.launch import ray_launcher

    monkeypatch.setattr(ray_launcher, "BUSY_WAIT_S", 0.01)
    registry = Registry(tmp_path / "results")
    _claim(registry, "held")
    with registry._write() as conn:  # held by another live process: our parent
        conn.execute("UPDATE runs SET pid = ? WHERE run_id = 'held'", (os.getppid(),))
    attempts = []

    def group():
        attempts.append(_claim(registry, "mine"))
        if len(attempts) == 2:
            registry.complete_run("held", 10)  # the holder finishes while we wait
        return _claim(registry, "held")

    assert ray_launcher._while_busy(registry, group, log=lambda *_: None) == "completed"
    assert attempts == ["new", "resume"]
    assert registry.get_run("mine")["status"] == "running"  # ours again, not stuck under a live pid
