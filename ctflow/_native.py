"""Leaving a process that loaded a native library with faulty exit handlers.

Some native libraries free their objects twice in their C-level exit handlers
(a plugin manager that frees its Qt objects twice, for one: a use-after-free
that aborts the process at random). The code that loads such a library names it
with :func:`skip_exit_handlers_of` (the engine names none itself); once one is
loaded, and Python's own clean-up is done, a process leaves without running
them.
"""

from __future__ import annotations

import os
import sys

#: the modules whose C-level exit handlers must not run, as the code that loads them names them
FAULTY_AT_EXIT: set[str] = set()


def skip_exit_handlers_of(module: str) -> None:
    """Say that the native library ``module`` (a module name) must not run its exit handlers."""
    FAULTY_AT_EXIT.add(module)


def leave_if_needed(code: int) -> None:
    """Flush and ``os._exit(code)`` when a library of :data:`FAULTY_AT_EXIT` is loaded; else return."""
    if any(name in sys.modules for name in FAULTY_AT_EXIT):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
