"""A test-only worker plugin: controllers that fail the way native solvers do.

Loaded only by the fault tests (MPC_STUDIO_WORKER_PLUGINS=fault_plugin with tests/plugins on
PYTHONPATH); tests/ is not part of the installed package, so no production server can import
it. A problem named ``fault_hang`` gets a controller that blocks in a C call (libc pause())
from its 151st step on, as a solver stuck in native code does; ``fault_segv`` one that reads
address 0 from native code (a segmentation fault) at its 151st step. Any other problem is
designed as usual.
"""

from __future__ import annotations

import ctypes
from typing import Any

FAULT_AT_STEP = 150  # after at least one chunk of samples was sent


class _Faulty:
    def __init__(self, inner: Any, mode: str) -> None:
        self._inner, self._mode, self._k = inner, mode, 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def step(self, *args: Any, **kwargs: Any) -> Any:
        if self._k == FAULT_AT_STEP:
            if self._mode == "hang":
                libc = ctypes.CDLL(None)
                while True:  # pause() returns only when a handled signal arrives
                    libc.pause()
            if self._mode == "segv":
                ctypes.string_at(0)  # a NULL read inside native code: SIGSEGV
        self._k += 1
        return self._inner.step(*args, **kwargs)


def wrap_design(design: Any) -> Any:
    def faulty_design(problem: Any) -> Any:
        ctrl = design(problem)
        name = getattr(problem, "name", "")
        if name in ("fault_hang", "fault_segv"):
            return _Faulty(ctrl, name.removeprefix("fault_"))
        return ctrl

    return faulty_design
