"""Launchers that spread a suite's grid over machines (see docs/scaling.md).

`ray_sweep` imports Ray only when called, so `asabench` works without the `ray` extra.
"""

from __future__ import annotations


def ray_sweep(suite, registry, **kwargs) -> dict:
    """`asabench.launch.ray_launcher.ray_sweep`: each independent cell of `suite` as a Ray task."""
    try:
        import ray  # noqa: F401
    except ImportError:
        from asabench.suites import SuiteError

        raise SuiteError("the ray launcher needs `pip install asabench[ray]`") from None
    from asabench.launch.ray_launcher import ray_sweep as _ray_sweep

    return _ray_sweep(suite, registry, **kwargs)


__all__ = ["ray_sweep"]
