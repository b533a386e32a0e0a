"""Clusters that ctflow starts itself, from the ``[workflow.cluster]`` table.

* ``kind = "local"`` (the default): a ``distributed.LocalCluster`` of worker
  processes on this machine.
* ``kind = "slurm" | "pbs" | "sge" | "lsf" | "htcondor"``: batch jobs through
  dask-jobqueue, one worker per job; ``options`` go to its cluster class as
  they are (``queue``, ``account``, ``walltime``, ``job_extra_directives``...).
* ``kind = "kubernetes"``: worker pods through dask-kubernetes' operator;
  ``options`` go to ``KubeCluster`` (``image``, ``namespace``...).

A scheduler address (``--scheduler tcp://...``, ``CTFLOW_SCHEDULER`` or
``[workflow] scheduler``) takes precedence: ctflow then attaches to that
cluster and never shuts it down. A cluster ctflow starts, it also stops.
Every worker loads the ``ctflow._worker`` preload.
"""

from __future__ import annotations

import importlib
import os
from typing import Any

from .errors import WorkflowError

JOBQUEUE = {"slurm": "SLURMCluster", "pbs": "PBSCluster", "sge": "SGECluster", "lsf": "LSFCluster",
            "htcondor": "HTCondorCluster"}
KINDS = ("local", *JOBQUEUE, "kubernetes")
PRELOAD = "ctflow._worker"


def _import(module: str, package: str, kind: str):
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise WorkflowError(f"[workflow.cluster] kind = {kind!r} needs the {package} package "
                            f"(pip install 'ctflow[cluster]'): {e}") from e


def _jobqueue(spec) -> Any:
    mod = _import("dask_jobqueue", "dask-jobqueue", spec.kind)
    cls = getattr(mod, JOBQUEUE[spec.kind])
    options = dict(spec.options)
    extra = list(options.pop("worker_extra_args", []))
    if "--preload" not in extra:
        extra += ["--preload", PRELOAD]
    try:
        return cls(cores=spec.threads, processes=1, memory=spec.memory or "4GiB", worker_extra_args=extra,
                   **options)
    except TypeError as e:
        raise WorkflowError(f"[workflow.cluster] options: {e}; see the {cls.__name__} documentation") from e


def _kubernetes(spec) -> Any:
    mod = _import("dask_kubernetes.operator", "dask-kubernetes", spec.kind)
    options = dict(spec.options)
    resources = options.pop("resources", None) or (
        {"limits": {"cpu": str(spec.threads), "memory": spec.memory}} if spec.memory else None)
    env = dict(options.pop("env", {}))
    env.setdefault("DASK_DISTRIBUTED__WORKER__PRELOAD", f"[{PRELOAD!r}]")
    return mod.KubeCluster(name=options.pop("name", "ctflow"), n_workers=spec.workers or 1,
                           resources=resources, env=env, **options)


def start(spec) -> Any:
    """Start the cluster that ``spec`` (a ``[workflow.cluster]`` table) describes; not a local one."""
    if spec.kind in JOBQUEUE:
        cluster = _jobqueue(spec)
        cluster.scale(jobs=spec.workers or 1)
        return cluster
    if spec.kind == "kubernetes":
        return _kubernetes(spec)
    raise WorkflowError(f"[workflow.cluster] kind = {spec.kind!r}: must be one of {', '.join(KINDS)}")


def describe(spec) -> str:
    """What ``start`` would submit: the batch job script, or the pods' spec (nothing is started)."""
    if spec.kind == "local":
        n = spec.workers or int(os.environ.get("CTFLOW_WORKERS", 0)) or (os.cpu_count() or 1)
        return f"a LocalCluster on this machine: {n} worker processes, {spec.threads} thread(s) each"
    if spec.kind in JOBQUEUE:
        cluster = _jobqueue(spec)
        try:
            return (f"# {spec.workers or 1} job(s) of this script, one dask worker each\n"
                    + cluster.job_script())
        finally:
            cluster.close()
    import json

    mod = _import("dask_kubernetes.operator", "dask-kubernetes", spec.kind)
    options = dict(spec.options)
    made = mod.make_cluster_spec(name=options.pop("name", "ctflow"), n_workers=spec.workers or 1,
                                 resources=options.pop("resources", None), **options)
    return json.dumps(made, indent=1)
