"""tools/gpu_quick.sh on the CPU: a suite paused by its deadline in one call resumes in the next.

The GPU calls run the script on a machine that keeps nothing between cold starts, so what has to
hold is the hand-over: call 1 trains until its deadline, pauses at a checkpoint and packs the
registry; call 2, on a fresh results folder, unpacks the carried parts and finishes the run. A
tiny CartpoleBalance suite keeps this to a couple of minutes. Both calls share the tests'
compilation cache (the hand-over of the registry is what is tested, not of the cache), so a warm
cache spares call 1 its compiles.
"""
from __future__ import annotations

import os
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

import conftest

ROOT = Path(__file__).resolve().parents[1]

SUITE = """
[suite]
name = "handover"
description = "gpu_quick.sh hand-over test"
tasks = ["CartpoleBalance"]
seeds = "0"
budgets = [0.1]
table_budget = { CartpoleBalance = 0.1 }

[train]
num_timesteps = 2_560
num_envs = 8
batch_size = 8
num_minibatches = 2
unroll_length = 8
num_updates_per_batch = 1
episode_length = 64
num_evals = 2
num_eval_envs = 4
checkpoint_every = 5
policy_hidden_layer_sizes = [8]
value_hidden_layer_sizes = [8]
adversary_hidden_layer_sizes = [8]

[methods]
ppo = "clean"

[attack]
steps = 1_000
kinds = []
fig6 = []
fig5 = false

[eval]
episodes = 2
mass_scales = []
damping_scales = []
cotrained = false
whitebox = []
dm_control = false
"""


def _checkout(tmp: Path) -> Path:
    """A stand-in checkout: tools/ and the package; no wheelhouse, no git."""
    repo = tmp / "repo"
    shutil.copytree(ROOT / "tools", repo / "tools", ignore=shutil.ignore_patterns("__pycache__"))
    (repo / "asabench").symlink_to(ROOT / "asabench")
    (repo / "suite.toml").write_text(SUITE)
    return repo


def _call(repo: Path, results: Path, out: Path, train_minutes: float) -> str:
    venv_bin = Path(sys.executable).parent  # python3 of the script is this interpreter
    env = dict(os.environ, PATH=f"{venv_bin}:{os.environ['PATH']}", OUT=str(out),
               QUICK_SUITE=str(repo / "suite.toml"), QUICK_RESULTS=str(results), QUICK_MINUTES="6",
               QUICK_TRAIN_MINUTES=str(train_minutes), QUICK_CARRY_MB="20", ASABENCH_COMMIT="test",
               ASABENCH_JAX_CACHE=conftest._CACHE, JAX_PLATFORMS="cpu")
    r = subprocess.run(["bash", str(repo / "tools" / "gpu_quick.sh")], cwd=repo, env=env,
                       capture_output=True, text=True, timeout=900)
    log = r.stdout + r.stderr
    assert r.returncode == 0, log[-3000:]
    return log


def _runs(results: Path) -> list[tuple]:
    with sqlite3.connect(results / "registry.sqlite") as db:
        return db.execute("SELECT run_id, status, steps_done, num_timesteps FROM runs "
                          "WHERE kind = 'train'").fetchall()


@pytest.mark.slow
def test_a_paused_suite_resumes_from_the_carried_registry(tmp_path):
    repo = _checkout(tmp_path)
    # Call 1: a 0.05-minute training stage pauses the run after its first iteration.
    log1 = _call(repo, tmp_path / "res1", tmp_path / "out1", train_minutes=0.05)
    parts = sorted((tmp_path / "out1").glob("registry.tar.gz.part*"))
    assert parts, log1[-3000:]
    (run_id, status, done, total), = _runs(tmp_path / "res1")
    assert status != "completed" and 0 < done < total, (status, done, total)

    # Call 2: a cold machine (empty results folder) with the parts carried in results/quick-carry.
    carry = repo / "results" / "quick-carry"
    carry.mkdir(parents=True)
    for p in parts:
        shutil.copy(p, carry / p.name)
    log2 = _call(repo, tmp_path / "res2", tmp_path / "out2", train_minutes=3)
    assert "unpacking the carried registry" in log2
    (run_id2, status2, done2, total2), = _runs(tmp_path / "res2")
    assert (run_id2, status2, done2) == (run_id, "completed", total2), log2[-3000:]
    with sqlite3.connect(tmp_path / "res2" / "registry.sqlite") as db:
        segments = db.execute("SELECT from_step FROM run_segments WHERE run_id = ? ORDER BY rowid",
                              (run_id,)).fetchall()
        evals = db.execute("SELECT COUNT(*) FROM evaluations WHERE run_id = ?", (run_id,)).fetchone()[0]
    # It resumed where call 1 paused, not from zero, and the clean evaluation followed.
    assert [s for (s,) in segments][0] == 0 and len(segments) == 2 and segments[1][0] > 0, segments
    assert evals >= 1
