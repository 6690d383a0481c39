"""Compiled per-point loops: numba, compiled on first use and cached on disk.

The per-pixel stages (back-projection, height-field binning, the simulator's
rays, texture coordinates and noise) touch every pixel of every frame; as numpy
array expressions they make a dozen passes over memory, as one compiled loop a
single pass. ``numba`` is imported only when a kernel is first called, so
commands that never touch a frame do not pay for it. The first call on a machine
compiles (about a second per kernel); later processes load the compiled code
from ``__pycache__``.

Every call runs in :func:`evland3d.signals.deferred`: a stop signal arriving while numba compiles
or loads a kernel (its ctypes callbacks would swallow the ``KeyboardInterrupt``: the signal lost, or
the kernel left without code, "no compiled object yet") is raised when the call returns. A kernel's
own loop runs without the GIL, where no Python handler runs anyway.
"""

from __future__ import annotations

import functools

from evland3d.signals import deferred


def kernel(func):
    """Compile ``func`` with numba (nopython, cached on disk) the first time it is called."""
    compiled = None

    @functools.wraps(func)
    def call(*args):
        nonlocal compiled
        with deferred():  # numba's import; the first call per argument types compiles (or loads the cache)
            if compiled is None:
                import numba

                compiled = numba.njit(cache=True, nogil=True)(func)
            return compiled(*args)

    return call


#: what :func:`warm_up` runs: each compiles (or loads) a module's kernels for the argument types its
#: callers use, on tiny inputs (registered by :func:`warm_up_by` where the module is imported)
_WARM_UPS: list = []


def warm_up_by(func):
    """Register ``func`` (no arguments) to call a module's kernels on tiny inputs; returns it unchanged."""
    _WARM_UPS.append(func)
    return func


def warm_up() -> None:
    """Compile or load every kernel of the modules imported so far, in one :func:`deferred` section.

    The companion calls it before its loop commands anything: a cold cache costs about a second per
    kernel then, not in flight, and a stop signal during it is raised when it is done (exit 130, the
    interrupted record), never lost in numba's callbacks."""
    with deferred():
        for func in list(_WARM_UPS):
            func()
