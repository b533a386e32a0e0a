"""Preloaded into the worker processes of the LocalCluster that ctflow starts.

* Ctrl-C at the terminal reaches the whole process group; the workers ignore it
  and let ctflow close the cluster, instead of each printing a traceback.
* pymeshlab's plugin manager frees Qt objects twice in its C-level exit
  handlers; a worker that loaded it leaves, after Python's own clean-up,
  without running them (see ctflow.cli._exit).
"""

from __future__ import annotations

import atexit
import os
import signal
import sys
import threading


def _skip_c_exit_handlers() -> None:
    if "pymeshlab" in sys.modules:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)


def dask_setup(worker) -> None:
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    atexit.register(_skip_c_exit_handlers)  # registered first, so it runs last
