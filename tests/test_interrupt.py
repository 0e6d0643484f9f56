"""A Ctrl-C or SIGTERM that something swallowed still stops the work at the next loop boundary."""

import signal

import pytest
import typer

from asabench import interrupt, runner
from asabench.cli import command
from asabench.registry import Registry
from conftest import swallowed_interrupt, tiny_config


@pytest.fixture(autouse=True)
def _no_request_left_behind():
    # The request is process-wide: one left set would stop the next file's training in this worker.
    yield
    interrupt.clear()
    interrupt._deferring = 0


def test_check_raises_once_per_request_and_clear_forgets_it():
    interrupt.check()  # nothing requested: no-op
    swallowed_interrupt(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt, match=f"signal {int(signal.SIGTERM)}"):
        interrupt.check()
    interrupt.check()  # acted on: a later loop in the same process runs
    swallowed_interrupt(signal.SIGINT)
    interrupt.clear()
    interrupt.check()


def test_a_swallowed_interrupt_pauses_training_before_its_next_iteration(tmp_path):
    reg = Registry(tmp_path)
    swallowed_interrupt(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        runner.train(tiny_config(method="ppo"), [0], reg, progress=False, log=lambda *_: None)
    (run,) = reg.find_runs()
    assert reg.shown_status(run) == "paused" and run["message"] == runner.INTERRUPTED, run
    assert run["steps_done"] == 0
    interrupt.check()  # the request was used up


def test_the_command_wrapper_exits_130_and_forgets_the_request():
    @command
    def work():
        swallowed_interrupt(signal.SIGINT)  # recorded, and its raise dropped
        raise KeyboardInterrupt

    with pytest.raises(typer.Exit) as e:
        work()
    assert e.value.exit_code == 130
    assert interrupt._requested is None


def test_the_dropped_interrupt_prints_no_traceback_but_other_dropped_errors_still_do(monkeypatch):
    from types import SimpleNamespace

    shown = []
    monkeypatch.setattr(interrupt, "_previous_hook", shown.append)
    dropped = SimpleNamespace(exc_value=KeyboardInterrupt("signal 2"))
    other = SimpleNamespace(exc_value=ValueError("a real bug"))
    swallowed_interrupt(signal.SIGINT)
    interrupt._unraisable(dropped)
    interrupt._unraisable(other)
    assert shown == [other]
    interrupt.clear()
    interrupt._unraisable(dropped)  # no request on record: not ours to hide
    assert shown == [other, dropped]


def test_a_request_during_a_deferred_write_waits_for_its_end_and_a_second_one_does_not():
    done = []
    with pytest.raises(KeyboardInterrupt):
        with interrupt.deferred():
            interrupt._handler(signal.SIGTERM, None)  # recorded, not raised: the write goes on
            done.append("written")
    assert done == ["written"] and interrupt._requested is None
    with pytest.raises(KeyboardInterrupt):
        with interrupt.deferred():
            interrupt._handler(signal.SIGINT, None)
            interrupt._handler(signal.SIGINT, None)  # the user insists: at once
            done.append("not reached")
    assert done == ["written"]
    interrupt.clear()
    with interrupt.deferred():  # no request: nothing raised
        done.append("quiet")
    assert done == ["written", "quiet"]


def test_a_stop_during_training_setup_is_held_until_a_loop_boundary(monkeypatch, tmp_path):
    # Issue 44: a KeyboardInterrupt raised inside JAX's tracing or compiling crashed the process at
    # exit. Training is one deferred block: the handler only records a stop, and the training loop
    # acts on it where it polls. Here the "compile" receives the signal and must run to its end.
    reached = []

    def setup_then_loop(cfg, todo, registry, **kwargs):
        interrupt._handler(signal.SIGTERM, None)  # during tracing/compiling: must not raise here
        reached.append("compiled")
        interrupt.check()  # the loop's boundary: acts on it
        reached.append("not reached")

    monkeypatch.setattr(runner, "_train_group_scoped", setup_then_loop)
    with pytest.raises(KeyboardInterrupt, match=f"signal {int(signal.SIGTERM)}"):
        runner._train_group(tiny_config(method="ppo"), [], None, progress=False, victim_policy=None, log=print)
    assert reached == ["compiled"]


@pytest.mark.slow
def test_sigterm_during_a_cold_compile_exits_130_without_a_native_crash(tmp_path):
    # The reproduction: an empty compile cache, SIGTERM while the first programs trace and
    # compile. Before the fix 3 of 6 such trials (20-50 s in) died with a segmentation fault
    # (rc 139) after the clean message. The signal goes right after the banner (printed once the
    # seeds are claimed, just before the first trace) and 5 s later, both inside the cold compile
    # (~30-60 s on this CPU), whatever the machine's load did to the start-up.
    import os
    import subprocess
    import sys
    import time
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    for extra in (0.0, 5.0):
        proc = subprocess.Popen(
            [sys.executable, "-m", "asabench.cli", "train", "--config", str(root / "suites" / "smoke.toml"),
             "--env", "CartpoleBalance", "--method", "ppo", "--steps", "1000", "--results",
             str(tmp_path / f"r{extra:g}"), "--no-progress"],
            cwd=root, env={**os.environ, "PYTHONUNBUFFERED": "1", "ASABENCH_JAX_CACHE": str(tmp_path / f"c{extra:g}")},
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        banner = proc.stdout.readline()  # blocks until the claim is done
        assert banner.startswith("training CartpoleBalance"), banner
        time.sleep(extra)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 130, (proc.returncode, err[-2000:])
        lines = [line for line in err.splitlines() if line.strip()]
        assert lines[-1].startswith("interrupted:"), err[-2000:]
        for bad in ("Segmentation", "double free", "pure virtual", "terminate called", "Traceback"):
            assert bad not in err, err[-2000:]
