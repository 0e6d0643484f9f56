"""Compile several lowered programs at once.

XLA compiles one program on one thread, and most of a cold start is compiling (CheetahRun's
evaluation grid: 66 of its 68 s on an H200, benchmarks/README.md). Programs that do not depend on
each other can compile side by side: the backend compile releases the GIL, so threads suffice.
Tracing and lowering stay with the caller, one program after another, because tracing may patch
shared Python objects (`evaluation.scaled_model` swaps an environment's model while it traces).
"""

from __future__ import annotations

import concurrent.futures
import os
from typing import Sequence

MAX_THREADS = 8
"""Compiles at a time: beyond a handful they contend for the cores and, on a GPU, for its
autotuning (benchmarks/README.md: 12 compiling processes each ran about 4x slower)."""


def compile_together(lowered: Sequence) -> list:
    """[`jax.stages.Lowered`] -> their compiled executables, in order.

    A stop request (Ctrl-C) waits for the compiles already running, as it would for one compile
    in the main thread; those not yet started are dropped.
    """
    if len(lowered) <= 1:
        return [low.compile() for low in lowered]
    threads = max(1, min(len(lowered), MAX_THREADS, os.cpu_count() or 1))
    pool = concurrent.futures.ThreadPoolExecutor(threads, thread_name_prefix="asabench-compile")
    try:
        futures = [pool.submit(low.compile) for low in lowered]
        return [f.result() for f in futures]
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
