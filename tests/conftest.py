"""Shared fixtures: the toy task plugin, a real LocalCluster, workflow files."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest

TOY = Path(__file__).parent / "toyplugin"

# The toy tasks are a real plugin: a dist-info with entry points on sys.path.
# Subprocesses and dask workers find it through PYTHONPATH.
if str(TOY) not in sys.path:
    sys.path.insert(0, str(TOY))
os.environ["PYTHONPATH"] = os.pathsep.join([str(TOY), *filter(None, [os.environ.get("PYTHONPATH")])])
os.environ.pop("CTFLOW_SCHEDULER", None)


@pytest.fixture(scope="session")
def cluster_address():
    """A real dask.distributed LocalCluster: 2 worker processes, 1 thread each."""
    from distributed import LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address="127.0.0.1:0",
                           worker_dashboard_address=None, silence_logs=40)
    yield cluster.scheduler_address
    cluster.close()


def write_workflow_files(directory: Path, text: str, *, arrays: Mapping[str, Any] | None = None,
                         name: str = "workflow.toml") -> Path:
    """Write a workflow file (``text``, dedented) and the ``.npy`` arrays it reads into ``directory``."""
    import numpy as np

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    for file, array in (arrays or {}).items():
        np.save(directory / file, array)
    path = directory / name
    path.write_text(textwrap.dedent(text))
    return path


@pytest.fixture(scope="session")
def workflow_files():
    """workflow_files(directory, text, arrays={"vol.npy": array}, name="workflow.toml") -> the file's path.

    Session-scoped, so that module-scoped fixtures (a computed toy workflow) use it too.
    """
    return write_workflow_files


@pytest.fixture
def write_workflow(tmp_path):
    """write_workflow(text, name="workflow.toml", arrays=None) -> path of a workflow file in tmp_path."""

    def write(text: str, name: str = "workflow.toml", arrays: Mapping[str, Any] | None = None) -> Path:
        return write_workflow_files(tmp_path, text, arrays=arrays, name=name)

    return write


def run_cli(*args: str, cwd: Path | None = None, env: dict | None = None, timeout: float = 120):
    """Run the real ``ctflow`` CLI in a subprocess."""
    full_env = dict(os.environ, **(env or {}))
    return subprocess.run([sys.executable, "-m", "ctflow.cli", *map(str, args)], cwd=cwd, env=full_env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def cli():
    return run_cli


def _require(condition: bool, reason: str) -> None:
    """Skip with ``reason`` when ``condition`` is false; in CI (CI=true), fail instead."""
    if condition:
        return
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"required in CI: {reason}")
    pytest.skip(reason)


@pytest.fixture
def require():
    """require(condition, reason): a test's external need (a Debian package, say).

    Outside CI a missing need skips the test with its reason; in CI it fails.
    """
    return _require


_EXIT_STATUS = {"code": 0}


def pytest_sessionfinish(session, exitstatus):
    _EXIT_STATUS["code"] = int(exitstatus)


def pytest_unconfigure(config):
    """Leave without faulty native exit handlers, keeping pytest's exit status (see ctflow._native)."""
    from ctflow._native import leave_if_needed

    leave_if_needed(_EXIT_STATUS["code"])
