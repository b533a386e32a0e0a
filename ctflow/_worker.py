"""Preloaded into the worker processes of the LocalCluster that ctflow starts.

Ctrl-C at the terminal reaches the whole process group; the workers ignore it
and let ctflow close the cluster, instead of each printing a traceback.
"""

from __future__ import annotations

import signal
import threading


def dask_setup(worker) -> None:
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
