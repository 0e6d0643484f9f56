"""Matrix-multiplication precision, scoped to the work that asks for it.

On these GPUs JAX's default float32 matmul can run as TF32, which breaks Playground training
(config `matmul_precision`, default 'highest'). Training, attacker training and every evaluation
path enter `scoped` with the precision of the run they compute, so none of them depends on what
an earlier command in the same process set; jit keys its caches on the scope, so a program traced
at one precision is never reused at another.
"""

from __future__ import annotations

import contextlib

PRECISIONS = ("default", "high", "highest", "bfloat16", "tensorfloat32", "float32")


@contextlib.contextmanager
def scoped(name: str):
    import jax

    if name not in PRECISIONS:
        raise ValueError(f"matmul precision '{name}' is not one of {', '.join(PRECISIONS)}")
    with jax.default_matmul_precision(name):
        yield


def current() -> str | None:
    """The precision in force here (None: JAX's default)."""
    import jax

    return jax.config.jax_default_matmul_precision
