"""Preloaded into the worker processes of the LocalCluster that ctflow starts.

* Ctrl-C at the terminal reaches the whole process group; the workers ignore it
  and let ctflow close the cluster, instead of each printing a traceback.
* A worker that loaded a library with faulty C-level exit handlers leaves,
  after Python's own clean-up, without running them (see ctflow._native).
"""

from __future__ import annotations

import atexit
import signal
import threading

from ._native import leave_if_needed


def dask_setup(worker) -> None:
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    atexit.register(leave_if_needed, 0)  # registered first, so it runs last
