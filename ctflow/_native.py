"""Leaving a process that loaded a native library with faulty exit handlers.

pymeshlab's plugin manager frees Qt objects twice in its C-level exit handlers
(a use-after-free that aborts the process at random). Once it is loaded, and
Python's own clean-up is done, a process leaves without running them.
"""

from __future__ import annotations

import os
import sys

FAULTY_AT_EXIT = ("pymeshlab",)


def leave_if_needed(code: int) -> None:
    """Flush and ``os._exit(code)`` when a library of :data:`FAULTY_AT_EXIT` is loaded; else return."""
    if any(name in sys.modules for name in FAULTY_AT_EXIT):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
