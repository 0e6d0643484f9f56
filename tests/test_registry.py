"""Tests of the results registry: ids, run claiming, idempotence, concurrency, crash safety."""

from __future__ import annotations

import math
import os
import re
import signal
import socket
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from asabench import registry as reg
from asabench.registry import (
    Registry,
    RegistryError,
    RunBusyError,
    RunNotFoundError,
    config_hash,
    make_eval_id,
    make_run_id,
)

REPO = Path(__file__).resolve().parents[1]

CFG = {"env": "CheetahRun", "method": "asa_ppo", "eta": 0.1, "kappa": 0.5, "lr": 3e-4, "seed": 0}


def _claim(r: Registry, run_id: str, **over):
    kw = dict(kind="train", task="CheetahRun", method="asa_ppo", eta=0.1, kappa=0.5, seed=0,
              config=CFG, code_version="abc123", packages={"jax": "0.10.2"}, device="cpu",
              num_timesteps=1000)
    kw.update(over)
    return r.claim_run(run_id, **kw)


def _spec(run_id: str, i: int = 0, **over) -> dict:
    spec = dict(run_id=run_id, attack="action", eta=0.1 * i, kappa=0.5, attacker=None,
                mass_scale=1.0, damping_scale=1.0, episodes=4, deterministic=True, backend="mjx")
    spec.update(over)
    return spec


def _set_row(root: Path, run_id: str, **cols) -> None:
    conn = sqlite3.connect(str(root / "registry.sqlite"))
    with conn:
        sets = ", ".join(f"{k} = ?" for k in cols)
        conn.execute(f"UPDATE runs SET {sets} WHERE run_id = ?", (*cols.values(), run_id))
    conn.close()


def _dead_pid() -> int:
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    pid = int(proc.stdout)
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
    return pid


def _child_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


# ----------------------------------------------------------------------- ids


def test_run_id_deterministic_and_distinct():
    a = make_run_id("train", CFG, 0)
    assert a == make_run_id("train", dict(reversed(list(CFG.items()))), 0)  # key order irrelevant
    assert a.startswith("cheetahrun-asa-ppo-") and a.endswith("-s0")
    assert all(c.isdigit() or c == "-" or "a" <= c <= "z" for c in a)
    assert make_run_id("train", CFG, 1) != a
    assert make_run_id("train", CFG, 1).rsplit("-s", 1)[0] == a.rsplit("-s", 1)[0]  # seeds share a prefix
    assert make_run_id("train", {**CFG, "lr": 1e-3}, 0) != a
    assert make_run_id("attack", CFG, 0) != a
    # seed inside the config is ignored in favour of the argument
    assert make_run_id("train", {**CFG, "seed": 7}, 0) == a
    # no env/method: falls back to kind
    assert make_run_id("attack", {"x": 1}, 3).startswith("attack-attack-")


def test_config_hash_ignores_seed():
    h = config_hash(CFG)
    assert re.fullmatch(r"[0-9a-f]{12}", h), h
    assert config_hash({**CFG, "seed": 99}) == h
    assert config_hash({**CFG, "lr": 1.0}) != h


def test_eval_id_deterministic_and_distinct():
    s = _spec("run-a", 1)
    e = make_eval_id(s)
    assert e == make_eval_id(dict(s))
    assert e == make_eval_id({**s, "note": "not part of identity"})
    assert e == make_eval_id({**s, "eta": 0.30000000000000004 - 0.2})  # float noise tolerated
    assert make_eval_id({**s, "kappa": 0}) == make_eval_id({**s, "kappa": 0.0})
    for key, value in [("run_id", "run-b"), ("attack", "obs"), ("eta", 0.2), ("episodes", 8),
                       ("deterministic", False), ("attacker", "att-1"), ("mass_scale", 1.5)]:
        assert make_eval_id({**s, key: value}) != e, key
    with pytest.raises(RegistryError):
        make_eval_id({"run_id": "x"})


def test_default_root(monkeypatch, tmp_path):
    monkeypatch.setenv("ASABENCH_RESULTS", str(tmp_path / "elsewhere"))
    assert reg.default_root() == (tmp_path / "elsewhere").resolve()
    monkeypatch.delenv("ASABENCH_RESULTS")
    monkeypatch.chdir(tmp_path)
    assert reg.default_root() == (tmp_path / "results").resolve()


# ---------------------------------------------------------------------- runs


def test_layout_and_schema(tmp_path):
    r = Registry(tmp_path / "res")
    assert (tmp_path / "res" / "registry.sqlite").is_file()
    assert r.runs_root == tmp_path / "res" / "runs"
    assert r.run_dir("abc") == tmp_path / "res" / "runs" / "abc"
    assert not r.run_dir("abc").exists()
    conn = sqlite3.connect(str(r.db_path))
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert conn.execute("PRAGMA user_version").fetchone()[0] == reg.SCHEMA_VERSION
    tables = {t for (t,) in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert {"runs", "curves", "evaluations"} <= tables
    conn.close()
    Registry(tmp_path / "res")  # reopening is harmless
    assert tables == set(reg.REGISTRY_TABLES)  # the foreign-database check knows every table we make


@pytest.mark.parametrize("table, named", [
    ("notes (x)", "notes"),
    # our table's name with someone else's columns: before, "SQLite error (no such column: task)"
    ("runs (run_id TEXT, status TEXT)", r"runs \(without column\(s\) code_version, .*task"),
])
def test_some_other_sqlite_database_is_refused_untouched(tmp_path, table, named):
    db = tmp_path / "registry.sqlite"
    conn = sqlite3.connect(str(db))
    conn.execute(f"CREATE TABLE {table}")
    conn.commit()
    conn.close()
    before = db.read_bytes()
    with pytest.raises(RegistryError, match=f"not an asabench registry .* table.s. {named}"):
        Registry(tmp_path)
    assert db.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["registry.sqlite"]


def test_claim_lifecycle(tmp_path):
    r = Registry(tmp_path)
    rid = make_run_id("train", CFG, 0)
    assert _claim(r, rid) == "new"
    run = r.get_run(rid)
    assert run["status"] == "running" and run["pid"] == os.getpid()
    assert run["host"] == socket.gethostname() and run["steps_done"] == 0
    assert run["config"] == CFG and run["packages"] == {"jax": "0.10.2"}
    assert run["config_hash"] == config_hash(CFG)

    # Held by this very (live) process with a fresh heartbeat: busy.
    with pytest.raises(RunBusyError, match=rid):
        _claim(r, rid)

    r.heartbeat(rid, 500)
    assert r.get_run(rid)["steps_done"] == 500
    r.complete_run(rid, 1000)
    assert r.get_run(rid)["status"] == "completed"
    assert _claim(r, rid) == "completed"
    assert r.get_run(rid)["steps_done"] == 1000  # untouched by a skipped claim

    # force: reset to a fresh start, reported as 'new'.
    assert _claim(r, rid, force=True) == "new"
    run = r.get_run(rid)
    assert run["status"] == "running" and run["steps_done"] == 0

    # failed -> resume, steps kept
    r.heartbeat(rid, 300)
    r.fail_run(rid, "boom")
    assert r.get_run(rid)["message"] == "boom"
    assert _claim(r, rid) == "resume"
    run = r.get_run(rid)
    assert run["status"] == "running" and run["steps_done"] == 300 and run["message"] is None


def test_segments_record_who_trained_which_steps(tmp_path):
    r = Registry(tmp_path)
    rid = make_run_id("train", CFG, 0)
    _claim(r, rid, code_version="old1", device="gpu:NVIDIA H100 x1")
    r.heartbeat(rid, 300)
    r.fail_run(rid, "paused")
    assert _claim(r, rid, code_version="new2", device="gpu:NVIDIA H200 x1") == "resume"
    segs = r.segments(rid)
    assert [(s["from_step"], s["code_version"], s["device"]) for s in segs] == [
        (0, "old1", "gpu:NVIDIA H100 x1"), (300, "new2", "gpu:NVIDIA H200 x1")]
    run = r.get_run(rid)  # the runs row keeps only the latest claimer; the segments keep both
    assert (run["code_version"], run["device"]) == ("new2", "gpu:NVIDIA H200 x1")
    assert list(r.segments_frame()["from_step"]) == [0, 300]

    # A claim that trains nothing (here: refused, steps unchanged) is replaced by the next one.
    r.fail_run(rid, "stopped; waiting for --resume")
    assert _claim(r, rid, code_version="old1", device="gpu:NVIDIA H100 x1") == "resume"
    assert [(s["from_step"], s["code_version"]) for s in r.segments(rid)] == [(0, "old1"), (300, "old1")]
    # Training really resumed from an earlier shared checkpoint: the stretch moves, those it overwrote go.
    r.restart_segment(rid, 0)
    assert [(s["from_step"], s["code_version"]) for s in r.segments(rid)] == [(0, "old1")]

    r.fail_run(rid, "stopped")
    assert _claim(r, rid, force=True, code_version="new3") == "new"  # a restart forgets the old stretches
    assert [(s["from_step"], s["code_version"]) for s in r.segments(rid)] == [(0, "new3")]


def _reopen_as_schema(r: Registry, version: int, *statements: str) -> Registry:
    """Turn r's file into what a registry of an older schema looks like, then open it again
    (which migrates it) and check that it is at today's schema."""
    conn = sqlite3.connect(str(r.db_path))
    with conn:
        for statement in statements:
            conn.execute(statement)
        conn.execute(f"PRAGMA user_version = {version}")
    conn.close()
    r2 = Registry(r.root)
    conn = sqlite3.connect(str(r2.db_path))
    assert conn.execute("PRAGMA user_version").fetchone()[0] == reg.SCHEMA_VERSION
    conn.close()
    return r2


def test_schema_1_registry_gains_segments_and_keeps_its_runs(tmp_path):
    r = Registry(tmp_path)
    rid = make_run_id("train", CFG, 0)
    _claim(r, rid)
    r.complete_run(rid, 1000)
    r2 = _reopen_as_schema(r, 1, "DROP TABLE run_segments")
    assert r2.get_run(rid)["status"] == "completed"
    # what the old runs row knew becomes the run's first stretch, so a later resume shows as a second
    assert [(s["from_step"], s["code_version"], s["device"]) for s in r2.segments(rid)] == [(0, "abc123", "cpu")]


def test_schema_2_registry_gains_diverged_counts_as_not_counted(tmp_path):
    r = Registry(tmp_path)
    _claim(r, "run-a")
    eid = r.put_evaluation({**_spec("run-a"), "returns": [1.0, 3.0]})
    r2 = _reopen_as_schema(r, 2, "ALTER TABLE evaluations DROP COLUMN diverged")
    old = r2.get_evaluation(eid)
    assert old["returns"] == [1.0, 3.0] and old["diverged"] is None  # not counted, which is not 0
    new = r2.put_evaluation({**_spec("run-a", i=1), "returns": [1.0, 2.0, 3.0], "diverged": 2})
    assert r2.get_evaluation(new)["diverged"] == 2
    assert list(r2.evaluations_frame().sort_values("created")["diverged"].fillna(-1)) == [-1, 2]


def test_schema_3_registry_gains_seed_groups_as_not_recorded(tmp_path):
    r = Registry(tmp_path)
    _claim(r, "run-a")
    r2 = _reopen_as_schema(r, 3, "ALTER TABLE run_segments DROP COLUMN seeds")
    assert [s["seeds"] for s in r2.segments("run-a")] == [None]  # the old stretch: not recorded
    r2.restart_segment("run-a", 0, [2, 0])
    assert [s["seeds"] for s in r2.segments("run-a")] == ["2,0"]
    assert list(r2.segments_frame()["seeds"]) == ["2,0"]


def test_put_evaluation_refuses_more_diverged_episodes_than_returns(tmp_path):
    r = Registry(tmp_path)
    _claim(r, "run-a")
    for bad in (3, -1):
        with pytest.raises(RegistryError, match="diverged"):
            r.put_evaluation({**_spec("run-a"), "returns": [1.0, 2.0], "diverged": bad})
    assert r.find_evaluations(run_id="run-a") == []  # nothing half-written


def test_claim_config_mismatch(tmp_path):
    r = Registry(tmp_path)
    _claim(r, "x-run")
    r.fail_run("x-run", "stop")
    with pytest.raises(RegistryError, match="config hash"):
        _claim(r, "x-run", config={**CFG, "lr": 1.0})
    assert _claim(r, "x-run", config={**CFG, "lr": 1.0}, force=True) == "new"


def test_stale_dead_pid_and_old_heartbeat(tmp_path):
    r = Registry(tmp_path, stale_after=600)
    _claim(r, "run-dead")
    _set_row(tmp_path, "run-dead", pid=_dead_pid())
    assert _claim(r, "run-dead") == "resume"
    assert r.get_run("run-dead")["pid"] == os.getpid()

    _claim(r, "run-old")
    # live pid on another host, fresh heartbeat: cannot tell it is dead -> busy
    _set_row(tmp_path, "run-old", host="some-other-host", pid=1)
    with pytest.raises(RunBusyError):
        _claim(r, "run-old")
    _set_row(tmp_path, "run-old", heartbeat=time.time() - 601)
    assert _claim(r, "run-old") == "resume"
    assert r.get_run("run-old")["host"] == socket.gethostname()

    # this host, live pid, heartbeat long past stale_after (a first compile can take that long):
    # the process answers for itself, so the run is busy, not stale
    _set_row(tmp_path, "run-old", heartbeat=time.time() - 3000)
    with pytest.raises(RunBusyError):
        _claim(r, "run-old")
    assert r.shown_status(r.get_run("run-old")) == "running"
    r.touch("run-old")
    assert time.time() - r.get_run("run-old")["heartbeat"] < 60 and r.get_run("run-old")["steps_done"] == 0
    # ... but an hour and more of silence under a live pid: the pid was reused by another process
    _set_row(tmp_path, "run-old", heartbeat=time.time() - 3700)
    assert r.shown_status(r.get_run("run-old")) == "stale" and _claim(r, "run-old") == "resume"


def test_find_runs_and_prefix_lookup(tmp_path):
    r = Registry(tmp_path)
    ids = []
    for seed in range(3):
        rid = make_run_id("train", CFG, seed)
        ids.append(rid)
        _claim(r, rid, seed=seed)
    _claim(r, "attack-x-s0", kind="attack", method="action", parent=ids[0], eta=0.2, config={"a": 1})
    assert [x["run_id"] for x in r.find_runs(kind="train")] == ids
    assert len(r.find_runs(eta=0.1 + 1e-12)) == 3  # float tolerance
    assert r.find_runs(eta=0.1 + 1e-6) == []
    assert [x["run_id"] for x in r.find_runs(seed=2)] == [ids[2]]
    assert [x["run_id"] for x in r.find_runs(parent=ids[0])] == ["attack-x-s0"]
    r.complete_run(ids[1], 10)
    assert [x["run_id"] for x in r.find_runs(status="completed")] == [ids[1]]

    assert r.get_run("attack-x")["run_id"] == "attack-x-s0"  # unique prefix
    with pytest.raises(RunNotFoundError) as err:
        r.get_run("cheetahrun")  # ambiguous prefix
    msg = str(err.value)
    assert "\n" not in msg and "is ambiguous" in msg and f"it matches {len(ids)} runs" in msg and ids[0] in msg

    with pytest.raises(RunNotFoundError) as err:
        r.get_run("nope-\nnothing")
    msg = str(err.value)
    assert "\n" not in msg and "nope-" in msg and "known runs:" in msg and str(tmp_path) in msg
    for blank in ("", "  "):  # not a dangling "did you mean" after matching '' to ''
        with pytest.raises(RunNotFoundError, match=r"^the run id is empty; known runs in registry .*: attack-x-s0"):
            r.get_run(blank)

    # Asked for an attacker, the known ones are listed, not the protagonists.
    with pytest.raises(RunNotFoundError, match=r"^no attacker run 'nope' in registry .*; known attacker runs: attack-x-s0$"):
        r.get_run("nope", kind="attack")
    with pytest.raises(RunNotFoundError, match=r"known training runs: cheetahrun"):
        r.get_run("nope", kind="train")

    empty = Registry(tmp_path / "empty")
    with pytest.raises(RunNotFoundError, match="known runs: none"):
        empty.get_run("abc")
    with pytest.raises(RunNotFoundError):
        empty.heartbeat("abc", 1)


# --------------------------------------------------------------- evaluations


def test_put_evaluation_idempotent(tmp_path):
    r = Registry(tmp_path)
    _claim(r, "run-a")
    spec = _spec("run-a", 1)
    assert not r.has_evaluation(spec)
    e1 = r.put_evaluation({**spec, "returns": [1.0, 2.0, 3.0, 6.0], "code_version": "v1"})
    e2 = r.put_evaluation({**spec, "returns": [1.0, 2.0, 3.0, 6.0], "code_version": "v1"})
    assert e1 == e2 == make_eval_id(spec)
    assert len(r.find_evaluations()) == 1
    assert r.has_evaluation(spec)
    assert r.has_evaluation({**spec, "eta": 0.1000000000001})
    assert not r.has_evaluation({**spec, "episodes": 5})
    row = r.get_evaluation(e1)
    assert row["returns"] == [1.0, 2.0, 3.0, 6.0]
    assert row["mean"] == pytest.approx(3.0)
    assert row["std"] == pytest.approx(math.sqrt(3.5))
    # copied from the run
    assert (row["task"], row["method"], row["train_eta"], row["train_kappa"], row["seed"]) == \
        ("CheetahRun", "asa_ppo", 0.1, 0.5, 0)
    assert row["deterministic"] is True
    assert r.get_evaluation("missing") is None
    assert len(r.find_evaluations(run_id="run-a", eta=0.1)) == 1
    assert r.find_evaluations(attack="obs") == []
    with pytest.raises(TypeError):
        r.find_evaluations(bogus=1)
    with pytest.raises(RunNotFoundError):
        r.put_evaluation({**_spec("no-such-run"), "returns": [1.0]})


def test_frames(tmp_path):
    r = Registry(tmp_path)
    assert list(r.curves_frame().columns) == ["run_id", "step", "kind", "value", "task", "method",
                                              "eta", "kappa", "seed", "parent"]
    assert len(r.evaluations_frame()) == 0 and "returns" in r.evaluations_frame().columns
    _claim(r, "run-a")
    r.add_curve("run-a", "train", [(0, 1.0), (10, 2.0)])
    r.add_curve("run-a", "train", [(10, 2.0), (20, 3.0)])  # re-written point replaced
    r.add_curve("run-a", "eval", [(10, 5.0)])
    assert r.get_curve("run-a", "train") == [(0, 1.0), (10, 2.0), (20, 3.0)]
    cf = r.curves_frame()
    assert len(cf) == 4 and set(cf["task"]) == {"CheetahRun"} and set(cf["seed"]) == {0}
    r.put_evaluation({**_spec("run-a"), "returns": [1.0, 3.0]})
    ef = r.evaluations_frame()
    assert "returns_json" not in ef.columns and ef["returns"].iloc[0] == [1.0, 3.0]
    assert ef["mean"].iloc[0] == pytest.approx(2.0)
    rf = r.runs_frame()
    assert list(rf["run_id"]) == ["run-a"] and rf["status"].iloc[0] == "running"


# ------------------------------------------------------- concurrency, crashes

_WRITER = textwrap.dedent(
    """
    import pathlib, sys, time
    from asabench.registry import Registry
    root, tag, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    other = "b" if tag == "a" else "a"
    flags = pathlib.Path(root).parent

    def signal(name):
        (flags / f"{name}-{tag}").touch()

    def wait_for(name):
        deadline = time.time() + 30
        while not (flags / f"{name}-{other}").exists():
            if time.time() > deadline:
                sys.exit(f"writer {tag}: writer {other} never reached {name!r}")
            time.sleep(0.002)

    # A wall-clock start time is not enough: on a loaded 2-core machine one writer's imports
    # can outlast the other's whole run. File flags make the overlap certain.
    signal("ready")
    wait_for("ready")
    r = Registry(root)  # concurrent first open: schema creation races too
    for i in range(n):
        r.put_evaluation(dict(run_id="run-" + tag, attack="action", eta=i * 1e-3, kappa=0.5,
                              episodes=3, deterministic=True, backend="mjx", task="T",
                              method="m", train_eta=0.0, train_kappa=0.0, seed=0,
                              returns=[i, i + 1.0, i + 2.0]))
        r.add_curve("run-" + tag, "train", [(i, float(i)), (i + n, -float(i))])
        if i == 0:
            # each writer's later rows come after the other's first row, so the spans interleave
            signal("first-row")
            wait_for("first-row")
    """
)


def test_two_concurrent_writers(tmp_path):
    root = tmp_path / "shared"
    procs = [subprocess.Popen([sys.executable, "-c", _WRITER, str(root), tag, "200"],
                              env=_child_env(), stderr=subprocess.PIPE, text=True)
             for tag in ("a", "b")]
    errs = [p.communicate(timeout=90)[1] for p in procs]
    # both writers' stderr: the one that fails first is often only waiting on the other
    assert [p.returncode for p in procs] == [0, 0], "\n".join(errs)
    r = Registry(root)
    assert r.integrity_check() == "ok"
    rows = r.find_evaluations()
    assert len(rows) == 400
    assert len(r.find_evaluations(run_id="run-a")) == 200
    assert len(r.curves_frame()) == 800
    for row in rows:
        assert row["mean"] == pytest.approx(sum(row["returns"]) / 3)
    # the two writers really overlapped in time (otherwise this tests nothing)
    span = {t: [x["created"] for x in rows if x["run_id"] == "run-" + t] for t in "ab"}
    assert min(span["a"]) < max(span["b"]) and min(span["b"]) < max(span["a"])


_OPENER = textwrap.dedent(
    """
    import pathlib, sys, time
    from asabench.registry import Registry
    go = pathlib.Path(sys.argv[2])
    pathlib.Path(sys.argv[3]).touch()
    while not go.exists():
        time.sleep(0)  # a yield, not a nap: the openers must hit the fresh file within microseconds
    Registry(sys.argv[1])
    """
)


def test_concurrent_first_opens_of_a_fresh_registry(tmp_path):
    # SQLite often refuses a journal-mode change that meets another opener's lock at once (no busy
    # handler); before the registry retried it, most runs of this test failed.
    for trial in range(8):
        root, go = tmp_path / f"r{trial}", tmp_path / f"go{trial}"
        ready = [tmp_path / f"ready{trial}-{k}" for k in range(4)]
        procs = [subprocess.Popen([sys.executable, "-c", _OPENER, str(root), str(go), str(flag)],
                                  env=_child_env(), stderr=subprocess.PIPE, text=True)
                 for flag in ready]
        deadline = time.time() + 60
        while not all(f.exists() for f in ready) and time.time() < deadline:
            time.sleep(0.005)
        go.touch()
        errs = [p.communicate(timeout=60)[1] for p in procs]
        assert [p.returncode for p in procs] == [0] * 4, "\n".join(errs)
        with sqlite3.connect(root / reg.DB_NAME) as conn:
            assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
            assert conn.execute("PRAGMA user_version").fetchone()[0] == reg.SCHEMA_VERSION


_LOOPER = textwrap.dedent(
    """
    import sys
    from asabench.registry import Registry
    r = Registry(sys.argv[1])
    i = 0
    while True:
        r.put_evaluation(dict(run_id="victim", attack="action", eta=i * 1e-3, kappa=0.0,
                              episodes=64, deterministic=False, backend="mjx", task="T",
                              method="m", train_eta=0.0, train_kappa=0.0, seed=0,
                              returns=[float(i + k) for k in range(64)]))
        r.add_curve("victim", "eval", [(j, float(i)) for j in range(50)])
        i += 1
    """
)


def test_sigkill_mid_write(tmp_path):
    r = Registry(tmp_path)
    proc = subprocess.Popen([sys.executable, "-c", _LOOPER, str(tmp_path)], env=_child_env(),
                            stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 60  # the child's imports alone can take seconds on a loaded machine
        while len(r.find_evaluations()) < 30:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.time() < deadline, "writer made no progress"
            time.sleep(0.02)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        proc.stderr.close()
    r2 = Registry(tmp_path)
    assert r2.integrity_check() == "ok"
    rows = r2.find_evaluations()
    assert len(rows) >= 30
    for row in rows:
        assert len(row["returns"]) == 64
        assert row["mean"] == pytest.approx(sum(row["returns"]) / 64)
    # still writable
    r2.put_evaluation({**_spec("victim"), "returns": [1.0], "task": "T", "method": "m",
                       "train_eta": 0.0, "train_kappa": 0.0, "seed": 0})


def test_corrupt_registry_file(tmp_path):
    (tmp_path / "registry.sqlite").write_bytes(b"this is not sqlite\x00\xff" * 200)
    with pytest.raises(RegistryError) as err:
        Registry(tmp_path)
    msg = str(err.value)
    assert "\n" not in msg and str(tmp_path / "registry.sqlite") in msg


def test_retraining_or_resuming_a_run_drops_its_evaluations_and_force_its_curves(tmp_path):
    r = Registry(tmp_path)
    victim, attacker, other = "victim-s0", "attacker-s0", "other-s0"
    for rid in (victim, attacker, other):
        _claim(r, rid)
        r.complete_run(rid, 1000)
        r.add_curve(rid, "eval", [(0, 1.0), (1000, 2.0)])
    r.put_evaluation({**_spec(victim), "returns": [1.0]})
    r.put_evaluation({**_spec(other, attacker=attacker), "returns": [2.0]})  # attacker used on another run
    r.put_evaluation({**_spec(other, i=1), "returns": [3.0]})

    assert _claim(r, victim) == "completed"  # a skipped claim changes nothing
    assert len(r.find_evaluations()) == 3
    assert _claim(r, victim, force=True) == "new"
    assert r.get_curve(victim, "eval") == []
    assert [e["run_id"] for e in r.find_evaluations()] == [other, other]

    r.fail_run(attacker, "stopped; waiting for --resume")  # as a pause leaves it
    assert _claim(r, attacker) == "resume"
    assert [e["returns"] for e in r.find_evaluations()] == [[3.0]]  # what the attacker did is gone
    assert r.get_curve(attacker, "eval") == [(0, 1.0), (1000, 2.0)]  # a resume keeps its curve
    assert r.get_curve(other, "eval") == [(0, 1.0), (1000, 2.0)]


def test_a_prefix_resolves_among_the_runs_of_one_kind(tmp_path):
    r = Registry(tmp_path)
    _claim(r, "t-nr-aaaa-s0")
    _claim(r, "t-nr-a025bbbb-s0", kind="attack", parent="t-nr-aaaa-s0")  # an attacker shares the prefix
    with pytest.raises(RunNotFoundError, match="ambiguous"):
        r.get_run("t-nr-a")
    assert r.get_run("t-nr-a", kind="train")["run_id"] == "t-nr-aaaa-s0"
    assert r.resolve_group("t-nr", kind="attack") == ["t-nr-a025bbbb-s0"]
    assert r.get_run("t-nr-a025bbbb-s0", kind="train")["kind"] == "attack"  # an exact id is never filtered
    # none of the kind: the other kind's match comes back, for the caller to say what it is
    assert r.get_run("t-nr-a0", kind="train")["kind"] == "attack"
    assert r.resolve_group("t-nr-aa", kind="attack") == ["t-nr-aaaa-s0"]


@pytest.mark.parametrize("key, old_value, new_value", [("entropy_estimator", "gaussian", "tanh"),
                                                        ("victim_action", "sample", "mean")])
def test_a_key_added_later_keeps_old_ids_at_the_value_old_runs_used(key, old_value, new_value):
    from asabench import config

    cfg = config.resolve({"env": "PendulumSwingup", "method": "asa", "eta": 0.05, "kappa": 0.05}).to_dict()
    if key == "victim_action":  # an attacker's key
        cfg["frozen_protagonist"] = "victims:0123456789ab"
    assert cfg[key] == old_value
    old = {k: v for k, v in cfg.items() if k != key}  # a run stored before the key existed
    assert make_run_id("train", cfg, 0) == make_run_id("train", old, 0)
    assert config_hash(cfg) == config_hash(old)
    changed = {**cfg, key: new_value}
    assert make_run_id("train", changed, 0) != make_run_id("train", cfg, 0) and config_hash(changed) != config_hash(cfg)
