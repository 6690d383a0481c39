"""Compiled per-point loops: numba, compiled on first use and cached on disk.

The per-pixel stages (back-projection, height-field binning, the simulator's
rays, texture coordinates and noise) touch every pixel of every frame; as numpy
array expressions they make a dozen passes over memory, as one compiled loop a
single pass. ``numba`` is imported only when a kernel is first called, so
commands that never touch a frame do not pay for it. The first call on a machine
compiles (about a second per kernel); later processes load the compiled code
from ``__pycache__``.
"""

from __future__ import annotations

import functools


def kernel(func):
    """Compile ``func`` with numba (nopython, cached on disk) the first time it is called."""
    compiled = None

    @functools.wraps(func)
    def call(*args):
        nonlocal compiled
        if compiled is None:
            import numba

            compiled = numba.njit(cache=True, nogil=True)(func)
        return compiled(*args)

    return call
