"""Ctrl-C and SIGTERM as a stop request that the work loops also poll.

Python runs a signal handler between bytecodes, wherever the main thread is. When that is inside
a callback whose exceptions are printed and dropped (JAX's `_xla_gc_callback` during XLA's
start-up is one), the KeyboardInterrupt never reaches the command, and a run would go on after
the user asked it to stop. The handler therefore also records the request, and the training and
evaluation loops call `check()` at each iteration or batch, where nothing can drop the exception.
"""
from __future__ import annotations

import contextlib
import signal
import sys

_requested: int | None = None  # the signal number of a stop request not yet acted on
_deferring = 0  # inside `deferred()`: record a first request, raise at its end


def _handler(signum, frame):
    global _requested
    first = _requested is None
    _requested = signum
    if _deferring and first:
        # The first request waits for the block; a second (the user insisting) raises now.
        sys.stderr.write("stop requested: finishing the step in progress (again to stop at once)\n")
        return
    raise KeyboardInterrupt(f"signal {signum}")


@contextlib.contextmanager
def deferred():
    """Hold a stop request until the block is done, then act on it.

    For writes that must finish once begun: a checkpoint stopped half-way leaves orbax's writer
    threads running into interpreter shutdown (a traceback at exit), and the registry without
    the curve points of a checkpoint that is on disk. And for JAX's tracing, lowering and
    compiling: a KeyboardInterrupt raised in the middle of them (between two bytecodes of JAX's
    Python, or in a callback XLA makes into Python) unwinds through MLIR and XLA objects that are
    not built for it, and the process then died at exit with a segmentation fault, "double free
    or corruption" or "pure virtual method called" after its clean message (issue 44: 3 of 8
    SIGTERMs during a cold CartpoleBalance compile on the 2-core CPU). Training runs inside this
    block and polls `check()` at every iteration, where raising is safe.
    """
    global _deferring
    _deferring += 1
    try:
        yield
    finally:
        _deferring -= 1
    if not _deferring:
        check()


_previous_hook = sys.unraisablehook


def _unraisable(info):
    # The dropped KeyboardInterrupt would print a traceback; the recorded request stands for it.
    if isinstance(info.exc_value, KeyboardInterrupt) and _requested is not None:
        return
    _previous_hook(info)


def install() -> None:
    """Route SIGINT and SIGTERM here (the CLI calls this; a library user keeps their own handlers)."""
    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)
    global _previous_hook
    if sys.unraisablehook is not _unraisable:
        _previous_hook = sys.unraisablehook
    sys.unraisablehook = _unraisable


def check() -> None:
    """Raise KeyboardInterrupt if a stop was requested and not yet acted on (and mark it acted on)."""
    global _requested
    if _requested is not None:
        signum, _requested = _requested, None
        raise KeyboardInterrupt(f"signal {signum}")


def clear() -> None:
    """The interrupt has reached the command: a later loop in the same process must not see it again."""
    global _requested
    _requested = None
