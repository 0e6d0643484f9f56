"""Matrix-multiplication precision is scoped to the work that asks for it (issue 43): training and
evaluation each run at their run's `matmul_precision`, and nothing is left set process-wide."""

import jax
import jax.numpy as jnp
import pytest

from asabench import precision, runner


def _dot_text():
    return jax.jit(lambda a, b: a @ b).lower(jnp.ones((4, 4)), jnp.ones((4, 4))).as_text()


def test_scoped_precision_reaches_the_traced_program_and_is_undone():
    before = precision.current()
    assert "HIGHEST" not in _dot_text()
    with precision.scoped("highest"):
        assert precision.current() == "highest"
        assert "HIGHEST" in _dot_text()  # jit keys its cache on the scope: no stale default program
    assert precision.current() == before
    assert "HIGHEST" not in _dot_text()
    with pytest.raises(ValueError, match="valid|one of"):
        with precision.scoped("tf64"):
            pass


def test_training_enters_its_configs_precision_and_leaves_none_behind(monkeypatch, tiny):
    seen = {}

    def fake(cfg, todo, registry, **kwargs):
        seen["precision"] = precision.current()
        seen["program"] = _dot_text()

    monkeypatch.setattr(runner, "_train_group_scoped", fake)
    before = precision.current()
    runner._train_group(tiny(matmul_precision="highest"), [], None, progress=False, victim_policy=None, log=print)
    assert seen["precision"] == "highest" and "HIGHEST" in seen["program"]
    assert precision.current() == before
