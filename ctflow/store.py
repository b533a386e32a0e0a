"""The artifact store's interface: entries, per-key locks, run records, progress and gc.

:class:`Store` is what the engine uses; :class:`ctflow.localstore.LocalStore`
(a directory) and :class:`ctflow.objstore.ObjectStore` (an object-store
prefix) implement it, and :func:`ctflow.stores.open_store` picks one for a URL.
Both keep the same layout::

    <store>/<task>/<key>/           one entry: the artifact and its meta.json
    <store>/<task>/.tmp-<key>-<id>/ an entry being written (never read)
    <store>/locks/<task>-<key>.lock a lock: pid, host, token; mtime is its heartbeat
    <store>/runs/<run>.json         which keys each run used
    <store>/runs/<run>.log          the output of the workers of a cluster that run started
    <store>/progress/<run>/<stage>.json  live progress of running stages
    <store>/failures/<task>-<key>.json   the error of the last failed attempt

An entry exists once its ``meta.json`` does, and ``meta.json`` is written
last, so an entry without a valid one never exists: a run killed at any point
leaves at most a partial entry and a stale lock (:mod:`ctflow.locks`), which
the next run ignores and takes over. How an entry is written and checked is
each implementation's; reading metadata, listing entries, run records,
progress, failures and gc are shared here.
"""

from __future__ import annotations

import abc
import contextlib
import hashlib
import json
import os
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from .errors import LockTimeout, StoreError
from .paths import is_remote, rmtree

META = "meta.json"
META_FORMAT = "ctflow.meta/1"
#: top-level directories of a store that are not tasks
RESERVED = ("locks", "runs", "progress", "failures", "corrupt", "sweeps")


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to a temporary file beside ``path``, fsync, and rename.

    On an object store one PUT is already atomic: the object is written whole.
    """
    if is_remote(path):
        path.write_text(text)
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def parse_size(text: str) -> int:
    """``"10G"``, ``"512MiB"`` or ``"1000"`` (bytes) to bytes."""
    t = text.strip().upper().removesuffix("B").removesuffix("I")
    units = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}
    try:
        if t and t[-1] in units:
            return int(float(t[:-1]) * units[t[-1]])
        return int(float(t))
    except ValueError as e:
        raise StoreError(f"--max-size {text!r}: expected a size such as 500M, 20G or 1T") from e


# ---------------------------------------------------------------- entries


@dataclass(frozen=True)
class Entry:
    task: str
    key: str
    path: Path
    meta: dict[str, Any]

    @property
    def size(self) -> int:
        return int(self.meta.get("size_bytes", 0))


class Store(abc.ABC):
    """The store interface (see the module docstring); ``root`` is a Path or a UPath.

    Open one with :func:`ctflow.stores.open_store`.
    """

    root: Any

    @property
    def url(self) -> str:
        return str(self.root)

    # paths
    def entry_path(self, task: str, key: str) -> Path:
        return self.root / task / key

    def lock_path(self, task: str, key: str) -> Path:
        return self.root / "locks" / f"{task}-{key}.lock"

    # reading
    def meta(self, task: str, key: str) -> dict[str, Any] | None:
        """The entry's metadata, or None when no valid entry exists."""
        try:
            meta = json.loads((self.entry_path(task, key) / META).read_text())
        except (OSError, ValueError):
            return None
        if meta.get("format") != META_FORMAT or meta.get("key") != key:
            return None
        return meta

    def has(self, task: str, key: str) -> bool:
        return self.meta(task, key) is not None

    def entries(self, task: str | None = None) -> Iterator[Entry]:
        if not self.root.is_dir():
            return
        tasks = [task] if task else sorted(
            p.name for p in self.root.iterdir() if p.is_dir() and p.name not in RESERVED
        )
        for t in tasks:
            d = self.root / t
            if not d.is_dir():
                continue
            for p in sorted(d.iterdir()):
                if p.name.startswith("."):
                    continue
                meta = self.meta(t, p.name)
                if meta is not None:
                    yield Entry(t, p.name, p, meta)

    # failures
    def record_failure(self, task: str, key: str, info: dict[str, Any]) -> None:
        atomic_write_text(self.root / "failures" / f"{task}-{key}.json", json.dumps(info, indent=1))

    def failure(self, task: str, key: str) -> dict[str, Any] | None:
        try:
            return json.loads((self.root / "failures" / f"{task}-{key}.json").read_text())
        except (OSError, ValueError):
            return None

    def clear_failure(self, task: str, key: str) -> None:
        with contextlib.suppress(FileNotFoundError):
            (self.root / "failures" / f"{task}-{key}.json").unlink()

    # progress
    def progress_dir(self, run_id: str) -> Path:
        return self.root / "progress" / run_id

    def write_progress(self, run_id: str, stage: str, info: dict[str, Any]) -> None:
        with contextlib.suppress(OSError):
            atomic_write_text(self.progress_dir(run_id) / f"{stage}.json", json.dumps(info))

    def read_progress(self, run_id: str) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        d = self.progress_dir(run_id)
        if d.is_dir():
            for p in d.glob("*.json"):
                with contextlib.suppress(OSError, ValueError):
                    out[p.stem] = json.loads(p.read_text())
        return out

    # runs
    def new_run_id(self) -> str:
        return datetime.now(UTC).strftime("%Y%m%dT%H%M%S%fZ") + "-" + uuid.uuid4().hex[:6]

    def write_run(self, record: dict[str, Any]) -> None:
        atomic_write_text(self.root / "runs" / f"{record['id']}.json", json.dumps(record, indent=1))

    def runs(self) -> list[dict[str, Any]]:
        """Run records, oldest first."""
        d = self.root / "runs"
        out = []
        if d.is_dir():
            for p in sorted(d.glob("*.json")):
                with contextlib.suppress(OSError, ValueError):
                    out.append(json.loads(p.read_text()))
        return out

    def finish_run(self, run_id: str) -> None:
        rmtree(self.progress_dir(run_id))

    # gc
    def gc(self, *, keep_runs: int | None = None, max_size: int | None = None,
           dry_run: bool = False) -> dict[str, Any]:
        """Remove what no kept run uses, least recently used first.

        ``keep_runs``: how many of the newest runs to keep (all when None).
        ``max_size``: stop removing once the store's entries fit in this many
        bytes. Runs still in progress always keep their keys.
        """
        runs = self.runs()
        finished = [r for r in runs if r.get("finished")]
        unfinished = [r for r in runs if not r.get("finished")]
        kept = finished if keep_runs is None else finished[len(finished) - keep_runs:] if keep_runs else []
        dropped = [r for r in finished if r not in kept]
        protected: set[tuple[str, str]] = set()
        last_used: dict[tuple[str, str], str] = {}
        for r in runs:
            for s in r.get("stages", {}).values():
                ident = (s["task"], s["key"])
                last_used[ident] = max(last_used.get(ident, ""), r.get("started", ""))
                if r in kept or r in unfinished:
                    protected.add(ident)
        entries = list(self.entries())
        total = sum(e.size for e in entries)
        candidates = [e for e in entries if (e.task, e.key) not in protected]
        candidates.sort(key=lambda e: last_used.get((e.task, e.key), e.meta.get("committed", "")))
        removed = []
        freed = 0
        for e in candidates:
            if max_size is not None and total - freed <= max_size:
                break
            if not dry_run:
                lock = self.lock(e.task, e.key)
                try:
                    lock.acquire(timeout=0)
                except LockTimeout:
                    continue
                try:
                    self._remove_entry(e.task, e.key)
                finally:
                    lock.release()
            removed.append(f"{e.task}/{e.key}")
            freed += e.size
        leftovers = self._remove_leftovers(dry_run)
        if not dry_run:
            for r in dropped:
                for suffix in (".json", ".log"):  # the record and its workers' log
                    with contextlib.suppress(FileNotFoundError):
                        (self.root / "runs" / f"{r['id']}{suffix}").unlink()
        return {
            "removed": removed,
            "freed_bytes": freed,
            "kept_entries": len(entries) - len(removed),
            "size_bytes": total - freed,
            "runs_dropped": len(dropped),
            "leftovers_removed": leftovers,
            "dry_run": dry_run,
        }

    # what each implementation does its own way
    @abc.abstractmethod
    def verify(self, task: str, key: str) -> list[str]:
        """The entry's files (or objects) that differ from its meta.json, missing or unknown ones."""

    @abc.abstractmethod
    def quick_check(self, task: str, key: str, meta: dict[str, Any] | None = None) -> list[str]:
        """Files missing or of the wrong size, without reading data (``meta``: when already read)."""

    @abc.abstractmethod
    def quarantine(self, task: str, key: str, reason: str):
        """Withdraw a corrupt entry so that it is recomputed, noting why under ``corrupt/``."""

    @abc.abstractmethod
    def lock(self, task: str, key: str):
        """The entry's lock (:mod:`ctflow.locks`), not yet acquired."""

    @abc.abstractmethod
    def begin(self, task: str, key: str):
        """Where the entry is written before its commit."""

    @abc.abstractmethod
    def abort(self, tmp) -> None:
        """Throw away what :meth:`begin` gave."""

    @abc.abstractmethod
    def commit(self, task: str, key: str, tmp, meta: dict[str, Any], *, replace: bool = False):
        """Record checksums and publish meta.json last; the caller holds the entry's lock."""

    @abc.abstractmethod
    def _remove_entry(self, task: str, key: str) -> None:
        """Remove a committed entry (the caller holds its lock)."""

    @abc.abstractmethod
    def _remove_leftovers(self, dry_run: bool) -> int:
        """Remove what killed runs left (partial entries without a live lock, stale locks); how many."""
