"""Keeping what C libraries print (qpOASES's licence banner) off the user's standard output."""

from __future__ import annotations

import contextlib
import ctypes
import io
import os
import sys

__all__ = ["quiet_stdout"]


def _flush_c_stdio() -> None:
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):  # no C library to call (e.g. Windows)
        pass


@contextlib.contextmanager
def quiet_stdout():
    """Discard what is written to standard output during the block, by C code or by Python.

    qpOASES prints its licence banner whenever CasADi builds one of its solvers, through C's
    stdout or, when CasADi routes its output to Python, through ``sys.stdout``; both go to
    /dev/null here (``sys.stdout`` is flushed before and restored after, so nothing printed
    before the block is lost).  Where file descriptor 1 cannot be redirected only
    ``sys.stdout`` is.
    """
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError, AttributeError):
        saved = None
    try:
        if saved is not None:
            with open(os.devnull, "wb") as null:
                os.dup2(null.fileno(), 1)
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        if saved is not None:
            _flush_c_stdio()  # the banner may still sit in C's stdout buffer
            os.dup2(saved, 1)
            os.close(saved)
