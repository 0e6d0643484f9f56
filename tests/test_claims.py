"""Overlapping seed groups train every seed (issue 44): a seed another live process holds is left
to it, the free seeds train, and the command still ends non-zero naming the held seed."""

import pytest

from asabench import runner
from asabench.registry import RunBusyError


def test_a_held_seed_is_left_to_its_process_and_the_free_seeds_train(registry, tiny):
    cfg = tiny(method="ppo")
    held = runner.run_ids(cfg, [1])[0]
    assert runner._claim(registry, cfg, 1, held, None, False) == "new"  # "another process": alive, running
    logs = []
    with pytest.raises(RunBusyError, match=r"seeds 1 are being trained by another process.*trained or found seeds 0"):
        runner.train(cfg, [0, 1], registry, progress=False, log=logs.append)
    free = runner.run_ids(cfg, [0])[0]
    assert registry.get_run(free)["status"] == "completed"
    assert registry.get_run(held)["status"] == "running"  # untouched: still its owner's
    assert any("seed 1 is left to the process that holds it" in line for line in logs)
    # every seed held: nothing is trained, one clear error, nothing changed
    with pytest.raises(RunBusyError, match="is running under pid"):
        runner.train(cfg, [1], registry, progress=False, log=logs.append)
    assert registry.get_run(held)["status"] == "running"
