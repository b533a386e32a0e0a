"""Running a workflow's stage graph on dask.

Each stage that is not cached becomes one dask task keyed
``<stage>-<key[:10]>``, depending on its upstream stages' tasks, so the dask
dashboard shows stage names and independent stages run at the same time.
Inside, a stage computes its chunks through ``StageContext.compute`` on the
same scheduler. Cached stages are resolved on the client and never submitted,
so a fully cached workflow starts no cluster at all.

The default scheduler is a ``dask.distributed.LocalCluster`` of processes, one
worker per core with one thread each and a memory limit; ``tcp://HOST:PORT``
attaches to an existing scheduler (which is left running); ``threads`` and
``sync`` run in this process for debugging.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import logging
import os
import socket
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

from . import preflight
from ._worker import LOG_ENV
from .config import WorkflowConfig
from .errors import WorkflowError
from .graph import StagePlan, plan
from .locks import now_iso
from .paths import is_remote
from .store import Store
from .stores import open_store

#: the engine's own libraries; a task adds its own (``Task.libraries``)
ENGINE_LIBRARIES = ("ctflow", "dask", "distributed", "zarr", "numcodecs", "pydantic")
SCHEDULER_ENV = "CTFLOW_SCHEDULER"


@cache
def library_versions(task_libraries: tuple[str, ...] = ()) -> dict[str, str]:
    """Python's version and those of the engine's and the task's libraries that are installed."""
    out = {"python": sys.version.split()[0]}
    for lib in (*ENGINE_LIBRARIES, *sorted(set(task_libraries) - set(ENGINE_LIBRARIES))):
        with contextlib.suppress(importlib.metadata.PackageNotFoundError):
            out[lib] = importlib.metadata.version(lib)
    return out


# ---------------------------------------------------------------- on a worker


def execute_stage(job: Mapping[str, Any], *upstream: Mapping[str, Any]) -> dict[str, Any]:
    """Compute one stage into the store, unless it is (or becomes) cached.

    Runs wherever the scheduler puts it. Never raises for a stage's own error:
    it returns ``{"status": "failed", "error": ...}`` so that independent
    stages finish, and its dependents are skipped.
    """
    from .context import InputArtifact, StageContext
    from .registry import get_task

    task_name, key, stage = job["task"], job["key"], job["stage"]
    store = open_store(job["store"])
    base = {"stage": stage, "task": task_name, "key": key,
            "artifact": str(store.entry_path(task_name, key))}
    for up in upstream:
        if up["status"] in ("failed", "skipped"):
            return {**base, "status": "skipped", "seconds": 0.0,
                    "error": f"upstream stage {up['stage']!r} {up['status']}"}
    if not job["force"] and store.has(task_name, key):
        return {**base, "status": "cached", "seconds": 0.0}
    lock = store.lock(task_name, key)
    lock.acquire()
    try:
        if not job["force"] and store.has(task_name, key):
            # another run computed it while we waited for the lock
            return {**base, "status": "cached", "seconds": 0.0, "waited": round(lock.waited, 3)}
        started, t0 = now_iso(), time.perf_counter()
        tmp = None
        try:
            tmp = store.begin(task_name, key)
            task = get_task(task_name)
            params = task.params.model_validate(job["params"])
            inputs = {}
            for slot, info in job["inputs"].items():
                meta = store.meta(info["task"], info["key"]) or {}
                inputs[slot] = InputArtifact(slot=slot, stage=info["stage"], task=info["task"], key=info["key"],
                                             kind=info["kind"], path=store.entry_path(info["task"], info["key"]),
                                             meta=meta)
            ctx = StageContext(stage=stage, task=task_name, key=key, params=params, path=tmp, inputs=inputs,
                               chunks=tuple(job["chunks"]), scheduler=job["scheduler"],
                               workflow_dir=Path(job["workflow_dir"]), run_id=job["run_id"], _store=store,
                               workflow_file=job.get("workflow_file", ""))
            task.check_code_version(job["parts"]["code_version"])
            returned = task.run(ctx)
            task.check_code_version(job["parts"]["code_version"])  # edited while it ran: not the key's
            metrics = {**ctx.metrics, **dict(returned or {})}
            seconds = time.perf_counter() - t0
            meta = {
                "stage": stage,
                "workflow": job["workflow"],
                "kind": job["kind"],
                "params": job["params"],
                "inputs": {slot: f"{i['task']}/{i['key']}" for slot, i in job["inputs"].items()},
                "code_version": job["parts"]["code_version"],
                "key_parts": job["parts"],
                "metrics": metrics,
                "versions": library_versions(tuple(task.libraries)),
                "host": socket.gethostname(),
                "pid": os.getpid(),
                "started": started,
                "seconds": round(seconds, 4),
                "run": job["run_id"],
            }
            store.commit(task_name, key, tmp, meta, replace=job["force"])
            store.clear_failure(task_name, key)
            return {**base, "status": "computed", "seconds": round(seconds, 4)}
        except Exception as e:
            if tmp is not None:
                store.abort(tmp)
            message = f"{type(e).__name__}: {e}".splitlines()[0] if str(e) else type(e).__name__
            trace = traceback.format_exc()
            if os.environ.get(LOG_ENV):  # a worker whose output goes to the run's log: the traceback too
                sys.stderr.write(f"ctflow: stage {stage!r} ({task_name}) failed, key {key[:12]}:\n{trace}\n")
                sys.stderr.flush()
            with contextlib.suppress(OSError):  # a full disk must not hide the stage's own error
                store.record_failure(task_name, key, {
                    "stage": stage, "error": message, "traceback": trace, "time": now_iso(),
                    "run": job["run_id"], "host": socket.gethostname(),
                })
            return {**base, "status": "failed", "seconds": round(time.perf_counter() - t0, 4), "error": message}
        except BaseException:
            if tmp is not None:
                store.abort(tmp)
            raise
    finally:
        lock.release()


# ---------------------------------------------------------------- on the client


@dataclass
class StageResult:
    stage: str
    task: str
    key: str
    status: str
    seconds: float
    artifact: str
    error: str | None = None
    note: str | None = None

    def to_json(self) -> dict[str, Any]:
        d = {"task": self.task, "key": self.key, "status": self.status, "seconds": self.seconds,
             "artifact": self.artifact}
        if self.error:
            d["error"] = self.error
        if self.note:
            d["note"] = self.note
        return d


@dataclass
class RunResult:
    workflow: str
    store: str
    run_id: str
    stages: dict[str, StageResult] = field(default_factory=dict)
    seconds: float = 0.0
    dashboard: str | None = None
    record_error: str | None = None
    #: the file the workers' output went to (a local cluster ctflow started), else None
    worker_log: str | None = None

    @property
    def ok(self) -> bool:
        return all(s.status in ("computed", "cached") for s in self.stages.values())

    @property
    def failed(self) -> list[str]:
        return [n for n, s in self.stages.items() if s.status not in ("computed", "cached")]

    def to_json(self) -> dict[str, Any]:
        return {"workflow": self.workflow, "store": self.store, "run": self.run_id,
                "stages": {n: s.to_json() for n, s in self.stages.items()}}


def scheduler_mode(scheduler: str | None) -> str:
    if scheduler in (None, "", "local", "processes"):
        return "local"
    if scheduler in ("threads", "sync"):
        return scheduler
    if scheduler.startswith(("tcp://", "tls://", "inproc://", "ws://", "wss://")):
        return "address"
    raise WorkflowError(
        f"--scheduler {scheduler!r}: must be local, threads, sync or a scheduler address such as tcp://127.0.0.1:8786"
    )


@contextlib.contextmanager
def open_client(scheduler: str, *, dashboard: bool = False, n_workers: int | None = None, cluster=None,
                worker_log: Path | None = None):
    """A distributed Client: one attached to an address, or on a cluster ctflow starts.

    ``cluster``: the ``[workflow.cluster]`` table (see :mod:`ctflow.clusters`);
    an address in ``scheduler`` takes precedence over it. ``worker_log``: the
    file that the workers of a local cluster write their output to.
    """
    from distributed import Client, LocalCluster

    if scheduler_mode(scheduler) == "address":
        try:
            client = Client(scheduler, timeout=os.environ.get("CTFLOW_CONNECT_TIMEOUT", "10s"))
        except OSError as e:
            raise WorkflowError(f"--scheduler {scheduler}: cannot connect: {e}") from e
        try:
            yield client
        finally:
            client.close()
        return
    if cluster is not None and cluster.kind != "local":
        from . import clusters

        started = clusters.start(cluster)
        client = Client(started)
        try:
            yield client
        finally:
            client.close()
            started.close()
        return
    import psutil

    n = (n_workers or (cluster.workers if cluster is not None else None)
         or int(os.environ.get("CTFLOW_WORKERS", 0)) or (os.cpu_count() or 1))
    threads = cluster.threads if cluster is not None else 1
    memory = int(psutil.virtual_memory().total * 0.8 / n)
    if cluster is not None and cluster.memory:
        from dask.utils import parse_bytes

        memory = parse_bytes(cluster.memory)
    local = LocalCluster(
        n_workers=n, threads_per_worker=threads, processes=True, memory_limit=memory,
        # a free port either way: the scheduler serves HTTP even without a dashboard
        dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR,
        worker_dashboard_address=None, preload=["ctflow._worker"],
        env={LOG_ENV: str(worker_log)} if worker_log is not None else None,
    )
    client = Client(local)
    try:
        yield client
    finally:
        client.close()
        local.close()


def _jobs(config: WorkflowConfig, plans: Mapping[str, StagePlan], run_id: str, mode: str,
          force: set[str]) -> dict[str, dict[str, Any]]:
    jobs = {}
    for name, p in plans.items():
        spec = config.stages[name]
        jobs[name] = {
            "stage": name, "task": p.task, "key": p.key, "kind": spec.kind, "params": spec.param_dict, "parts": p.parts,
            "inputs": {slot: {"stage": up, "task": plans[up].task, "key": plans[up].key,
                              "kind": config.stages[up].kind} for slot, up in spec.inputs.items()},
            "store": config.store_url, "run_id": run_id, "chunks": list(config.workflow.chunks),
            "scheduler": "distributed" if mode in ("local", "address") else mode,
            "workflow": config.workflow.name, "workflow_dir": str(config.directory), "force": name in force,
            "workflow_file": str(config.path),
        }
    return jobs


ProgressCallback = Callable[[str, Mapping[str, Any]], None]


@dataclass
class _Variant:
    """One workflow configuration inside a (possibly multi-variant) run."""

    config: WorkflowConfig
    plans: dict[str, StagePlan]
    selected: list[str]
    forced: set[str]
    store: Store
    run_id: str
    record: dict[str, Any]
    result: RunResult
    done: dict[str, dict[str, Any]] = field(default_factory=dict)
    node_of: dict[str, str] = field(default_factory=dict)
    notes: dict[str, str] = field(default_factory=dict)


def _prepare(config: WorkflowConfig, only: list[str], force: list[str], scheduler: str | None) -> _Variant:
    for flag, names in (("--only", only), ("--force", force)):
        for s in names:
            if s not in config.stages:
                raise WorkflowError(f"{flag} {s}: no such stage; stages are: {', '.join(config.order)}")
    plans = plan(config)
    selected = config.order
    if only:
        wanted: set[str] = set()
        for s in only:
            wanted.update(config.upstream(s))
        selected = [s for s in config.order if s in wanted]
    forced: set[str] = set()
    for s in force:
        forced.update(config.downstream(s))
    forced &= set(selected)
    store = open_store(config.store_url)
    to_compute = [s for s in selected if s in forced or not store.has(plans[s].task, plans[s].key)]
    if to_compute:
        preflight.check(config, to_compute, store_root=store.root,
                        memory_limit=preflight.memory_limit(config, scheduler_mode(scheduler)))
    store.root.mkdir(parents=True, exist_ok=True)
    run_id = store.new_run_id()
    record = {"id": run_id, "workflow": config.workflow.name, "file": str(config.path), "started": now_iso(),
              "finished": None, "scheduler": scheduler or "local", "host": socket.gethostname(),
              "overrides": dict(config.overrides),
              "stages": {s: {"task": plans[s].task, "key": plans[s].key} for s in selected}}
    store.write_run(record)
    return _Variant(config, plans, list(selected), forced, store, run_id, record,
                    RunResult(config.workflow.name, str(store.root), run_id))


def _usable_cache(v: _Variant) -> set[str]:
    """The selected stages whose cached entries may be used as they are.

    A cached entry is checked by stat (every file there, of its recorded
    size); one that feeds a stage about to run is checked in full against its
    checksums, since that stage reads it anyway. A corrupt entry is moved to
    ``<store>/corrupt/`` and recomputed, and the run says so.
    """
    cached: set[str] = set()
    for s in v.selected:
        p = v.plans[s]
        meta = None if s in v.forced else v.store.meta(p.task, p.key)
        if meta is None:
            continue
        bad = v.store.quick_check(p.task, p.key, meta)
        if bad:
            v.store.quarantine(p.task, p.key, f"missing or resized: {', '.join(bad[:5])}")
            v.notes[s] = f"recomputed: its cached artifact was corrupt ({bad[0]})"
            continue
        cached.add(s)
    verified: set[str] = set()
    changed = True
    while changed:
        changed = False
        for s in v.selected:
            if s in cached:
                continue
            for up in v.config.stages[s].inputs.values():
                if up in cached and up not in verified:
                    verified.add(up)
                    p = v.plans[up]
                    bad = v.store.verify(p.task, p.key)
                    if bad:
                        v.store.quarantine(p.task, p.key, f"checksum mismatch: {', '.join(bad[:5])}")
                        v.notes[up] = f"recomputed: its cached artifact was corrupt ({bad[0]})"
                        cached.discard(up)
                        changed = True
    return cached


def run(config: WorkflowConfig, **kwargs: Any) -> RunResult:
    """Compute every stage of one workflow that is not cached (see the module docstring)."""
    return run_many([config], **kwargs)[0]


def run_many(
    configs: list[WorkflowConfig],
    *,
    scheduler: str | None = None,
    only: Iterable[str] = (),
    force: Iterable[str] = (),
    dashboard: bool = False,
    on_event: ProgressCallback | None = None,
    keep_open: Callable[[Any], None] | None = None,
    verbose: bool = False,
) -> list[RunResult]:
    """Run several variants of a workflow as one dask graph.

    Stages with the same key in several variants (a sweep's shared upstream)
    are one task, computed once; the variants' other stages run concurrently.
    Each variant gets its own run record and result; a failed variant does not
    stop the others.

    The workers of a local cluster write their output (logs, warnings,
    distributed's reports of failed chunks) to :func:`worker_log_path`, not to
    the terminal; with ``verbose``, ``on_event("log", {"line": ...})`` passes
    each of its lines on while the run lasts.
    """
    t0 = time.perf_counter()
    only, force = list(only), list(force)
    scheduler = scheduler or os.environ.get(SCHEDULER_ENV) or configs[0].workflow.scheduler
    mode = scheduler_mode(scheduler)
    variants = [_prepare(c, only, force, scheduler) for c in configs]
    nodes: dict[str, dict[str, Any]] = {}  # dask key -> {"job", "ups": [dask key | cached result]}
    for v in variants:
        jobs = _jobs(v.config, v.plans, v.run_id, mode, v.forced)
        cached = _usable_cache(v)
        for s in v.selected:
            p = v.plans[s]
            if s in cached:
                v.done[s] = {"stage": s, "task": p.task, "key": p.key, "status": "cached", "seconds": 0.0,
                             "artifact": str(v.store.entry_path(p.task, p.key))}
                if on_event:
                    on_event("cached", v.done[s])
                continue
            dk = p.dask_key
            v.node_of[s] = dk
            if dk in nodes:
                nodes[dk]["job"]["force"] |= jobs[s]["force"]
                continue
            ups = [v.node_of[up] if up in v.node_of else v.done[up]
                   for up in v.config.stages[s].inputs.values()]
            nodes[dk] = {"job": jobs[s], "ups": ups}
    try:
        if nodes:
            results = _execute(nodes, mode, scheduler, variants, dashboard=dashboard, on_event=on_event,
                               keep_open=keep_open, verbose=verbose)
            for v in variants:
                for s, dk in v.node_of.items():
                    v.done[s] = dict(results[dk])
                    if s in v.notes:
                        v.done[s]["note"] = v.notes[s]
    finally:
        for v in variants:
            for s in v.selected:
                if s in v.done:
                    d = v.done[s]
                    v.result.stages[s] = StageResult(s, d["task"], d["key"], d["status"], d.get("seconds", 0.0),
                                                     d["artifact"], d.get("error"), d.get("note"))
                    v.record["stages"][s]["status"] = d["status"]
                    if d.get("note"):
                        v.record["stages"][s]["note"] = d["note"]
            v.record["finished"] = now_iso()
            v.record["status"] = "ok" if v.result.ok and len(v.result.stages) == len(v.selected) else "failed"
            try:
                v.store.write_run(v.record)
            except OSError as e:  # a full disk: the stages' own results still stand
                v.result.record_error = f"cannot write the run record {v.run_id}: {e.strerror or e}"
            v.store.finish_run(v.run_id)
            v.result.seconds = time.perf_counter() - t0
            if dashboard:
                v.result.dashboard = variants[0].result.dashboard
    return [v.result for v in variants]


def worker_log_path(store: Store, run_id: str) -> Path:
    """Where the workers' output of run ``run_id`` goes: beside its record, ``<store>/runs/<run>.log``.

    A store in an object store keeps it in the user's cache directory instead.
    """
    if is_remote(store.root):
        from .keys import cache_dir

        return cache_dir() / "logs" / f"{run_id}.log"
    return Path(store.root) / "runs" / f"{run_id}.log"


class _LogTail:
    """The lines added to a file since the last look."""

    def __init__(self, path: Path | None):
        self.path, self.offset, self.rest = path, 0, b""

    def lines(self) -> list[str]:
        if self.path is None:
            return []
        try:
            with open(self.path, "rb") as f:
                f.seek(self.offset)
                data = f.read()
        except OSError:
            return []
        self.offset += len(data)
        *whole, self.rest = (self.rest + data).split(b"\n")
        return [line.decode("utf-8", "replace") for line in whole]


def _execute(nodes: dict[str, dict[str, Any]], mode: str, scheduler: str | None, variants: list[_Variant], *,
             dashboard: bool, on_event: ProgressCallback | None,
             keep_open: Callable[[Any], None] | None, verbose: bool = False) -> dict[str, dict[str, Any]]:
    from dask import delayed

    def build() -> dict[str, Any]:
        built: dict[str, Any] = {}
        for dk, node in nodes.items():  # insertion order is topological
            ups = [built[u] if isinstance(u, str) else u for u in node["ups"]]
            built[dk] = delayed(execute_stage, pure=False)(node["job"], *ups, dask_key_name=dk)
        return built

    seen: set[str] = set()
    cluster = variants[0].config.workflow.cluster
    local = mode == "local" and cluster.kind == "local"
    log = worker_log_path(variants[0].store, variants[0].run_id) if local else None
    tail = _LogTail(log if verbose else None)

    def poll(finished: Callable[[], dict[str, dict[str, Any]]]) -> None:
        if on_event is None:
            return
        for line in tail.lines():
            on_event("log", {"line": line})
        for v in variants:
            for info in v.store.read_progress(v.run_id).values():
                on_event("progress", info)
        for dk, r in finished().items():
            if dk not in seen:
                seen.add(dk)
                on_event(r["status"], r)

    def report(results: dict[str, dict[str, Any]]) -> None:
        for dk, r in results.items():
            if dk not in seen and on_event:
                seen.add(dk)
                on_event(r["status"], r)

    keys = list(nodes)
    if mode in ("threads", "sync"):
        import dask

        built = build()
        with ThreadPoolExecutor(1) as pool:
            fut = pool.submit(dask.compute, *[built[k] for k in keys], scheduler=mode)
            while True:
                try:
                    values = fut.result(timeout=0.25)
                    break
                except TimeoutError:
                    poll(dict)
        results = dict(zip(keys, values, strict=True))
        report(results)
        return results

    from distributed import wait

    if log is not None:
        with contextlib.suppress(OSError):
            log.parent.mkdir(parents=True, exist_ok=True)
            log.touch()
    with open_client(scheduler or "local", dashboard=dashboard, cluster=cluster, worker_log=log) as client:
        workers = client.scheduler_info().get("workers", {})
        for v in variants:
            v.record["cluster"] = {"scheduler": client.scheduler.address, "workers": len(workers),
                                   "threads": sum(w.get("nthreads", 0) for w in workers.values())}
            if log is not None:
                v.record["worker_log"] = str(log)
                v.result.worker_log = str(log)
            v.store.write_run(v.record)
        if dashboard:
            for v in variants:
                v.result.dashboard = client.dashboard_link
                v.record["dask_dashboard"] = client.dashboard_link
                v.store.write_run(v.record)
            if on_event:
                on_event("dashboard", {"url": client.dashboard_link})
        built = build()
        futures = dict(zip(keys, client.compute([built[k] for k in keys]), strict=True))

        def finished() -> dict[str, dict[str, Any]]:
            return {k: f.result() for k, f in futures.items() if f.done()}

        pending = list(futures.values())
        while pending:
            with contextlib.suppress(TimeoutError):
                wait(pending, timeout=0.25)
            pending = [f for f in pending if not f.done()]
            poll(finished)
        results = {k: f.result() for k, f in futures.items()}
        report(results)
        if keep_open is not None:
            keep_open(client)
    if on_event is not None:
        for line in tail.lines():  # what the workers wrote while they shut down
            on_event("log", {"line": line})
    with contextlib.suppress(OSError):
        if log is not None and log.stat().st_size == 0:  # the workers said nothing: no file to keep
            log.unlink()
            for v in variants:
                v.record.pop("worker_log", None)
                v.result.worker_log = None
    return results
