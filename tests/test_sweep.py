"""Several sweeps on one registry: a cell held by a live process is skipped, not fatal."""

from pathlib import Path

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
