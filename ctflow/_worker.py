"""Preloaded into the worker processes of the LocalCluster that ctflow starts.

* Ctrl-C at the terminal reaches the whole process group; the workers ignore it
  and let ctflow close the cluster, instead of each printing a traceback.
* A worker that loaded a library with faulty C-level exit handlers leaves,
  after Python's own clean-up, without running them (see ctflow._native).
* With ``CTFLOW_WORKER_LOG`` set (the runner sets it for the cluster it
  starts), the worker's stdout and stderr (distributed's "Compute Failed"
  blocks, warnings, libraries' prints) go to that file, not to the terminal.
"""

from __future__ import annotations

import atexit
import os
import signal
import threading

from ._native import leave_if_needed

LOG_ENV = "CTFLOW_WORKER_LOG"


def redirect_output(path: str) -> None:
    """Send this process's stdout and stderr (file descriptors 1 and 2) to ``path``, appending."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        for target in (1, 2):
            os.dup2(fd, target)
    finally:
        os.close(fd)


def dask_setup(worker) -> None:
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    if os.environ.get(LOG_ENV):
        try:
            redirect_output(os.environ[LOG_ENV])
        except OSError:  # an unwritable log: the terminal, as without one
            pass
    atexit.register(leave_if_needed, 0)  # registered first, so it runs last
