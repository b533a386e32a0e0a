"""The artifact store: crash-safe commits, per-key locks, run records and gc.

Layout::

    <store>/<task>/<key>/           one entry: the artifact and its meta.json
    <store>/<task>/.tmp-<key>-<id>/ an entry being written (never read)
    <store>/locks/<task>-<key>.lock a lock: pid, host, token; mtime is its heartbeat
    <store>/runs/<run>.json         which keys each run used
    <store>/runs/<run>.log          the output of the workers of a cluster that run started
    <store>/progress/<run>/<stage>.json  live progress of running stages
    <store>/failures/<task>-<key>.json   the error of the last failed attempt

An entry is written into a temporary directory, ``meta.json`` is written last,
and the directory is renamed into place, so an entry without a valid
``meta.json`` never exists. A run killed at any point leaves at most a
temporary directory and a stale lock, which the next run ignores and takes over.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import socket
import threading
import time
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
HEARTBEAT_S = 2.0
STALE_AFTER_S = 30.0
#: top-level directories of a store that are not tasks
RESERVED = ("locks", "runs", "progress", "failures", "corrupt", "sweeps")


def now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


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


def _fsync_dir(path: Path) -> None:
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


# ---------------------------------------------------------------- locks


def _process_start(pid: int) -> float | None:
    import psutil

    try:
        p = psutil.Process(pid)
        if p.status() == psutil.STATUS_ZOMBIE:
            return None
        return p.create_time()
    except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
        return None


def holder_process_gone(info: dict[str, Any]) -> str | None:
    """Why a lock's holder is known dead (its process on this host is gone or was restarted), or None."""
    if info.get("host") != socket.gethostname():
        return None
    start = _process_start(int(info.get("pid", -1)))
    if start is None:
        return f"process {info.get('pid')} is gone"
    recorded = info.get("process_start")
    if recorded is not None and abs(start - recorded) > 1.0:
        return f"process {info.get('pid')} was restarted"
    return None


class Lock:
    """An exclusive lock on one store entry, safe across processes and hosts.

    The lock file is created with ``O_EXCL``. Its holder touches it every
    ``HEARTBEAT_S`` seconds. A lock is stale when its process is gone (same
    host) or its heartbeat is older than ``STALE_AFTER_S`` (any host); a stale
    lock is taken over. Waiters poll, so a second run waits for the first.
    """

    def __init__(self, path: Path):
        self.path = path
        self.token = uuid.uuid4().hex
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.waited = 0.0

    def _info(self) -> dict[str, Any]:
        return {
            "token": self.token,
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "process_start": _process_start(os.getpid()),
            "since": now_iso(),
        }

    def _try_create(self) -> bool:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "w") as f:
            json.dump(self._info(), f)
            f.flush()
            os.fsync(f.fileno())
        return True

    @staticmethod
    def holder(path: Path) -> dict[str, Any] | None:
        try:
            info = json.loads(path.read_text())
            info["heartbeat_age"] = time.time() - path.stat().st_mtime
            return info
        except (OSError, ValueError):
            return None

    @classmethod
    def is_stale(cls, path: Path) -> tuple[bool, str]:
        try:
            age = time.time() - path.stat().st_mtime
        except FileNotFoundError:
            return False, "gone"
        info = cls.holder(path)
        if info is None:
            # being written right now, or left half-written by a crash
            return (age > 5.0), "unreadable"
        gone = holder_process_gone(info)
        if gone:
            return True, gone
        if age > STALE_AFTER_S:
            return True, f"no heartbeat for {age:.0f} s"
        return False, "held"

    def _break(self) -> None:
        """Take a stale lock away, without stealing one that was just renewed."""
        before = self.holder(self.path)
        grave = self.path.with_name(f"{self.path.name}.stale-{uuid.uuid4().hex[:8]}")
        try:
            os.rename(self.path, grave)
        except FileNotFoundError:
            return
        after = self.holder(grave)
        if before and after and before.get("token") != after.get("token"):
            # someone took the lock between our look and our rename: give it back
            with contextlib.suppress(OSError):
                os.link(grave, self.path)
        with contextlib.suppress(OSError):
            os.unlink(grave)

    def acquire(self, timeout: float | None = None) -> None:
        start = time.monotonic()
        delay = 0.05
        while not self._try_create():
            stale, _why = self.is_stale(self.path)
            if stale:
                self._break()
                continue
            if timeout is not None and time.monotonic() - start > timeout:
                info = self.holder(self.path) or {}
                raise LockTimeout(
                    f"{self.path}: held by pid {info.get('pid')} on {info.get('host')} "
                    f"since {info.get('since')}; gave up after {timeout:.0f} s"
                )
            time.sleep(delay)
            delay = min(delay * 1.5, 0.5)
        self.waited = time.monotonic() - start
        self._stop.clear()
        self._thread = threading.Thread(target=self._beat, name=f"ctflow-lock-{self.path.name}", daemon=True)
        self._thread.start()

    def _beat(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            with contextlib.suppress(OSError):
                os.utime(self.path)

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        info = self.holder(self.path)
        if info and info.get("token") == self.token:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)

    def __enter__(self) -> Lock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()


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


class Store:
    """A store rooted at a local directory (see the module docstring).

    ``Store("s3://bucket/prefix")`` gives an :class:`ctflow.objstore.ObjectStore`
    instead: the same interface on an object store.
    """

    def __new__(cls, root: str | Path):
        if cls is Store and is_remote(root):
            from .objstore import ObjectStore

            return super().__new__(ObjectStore)
        return super().__new__(cls)

    def __init__(self, root: str | Path):
        root_s = str(root)
        if "://" in root_s and not root_s.startswith("file://"):
            from .paths import REMOTE_SCHEMES

            raise StoreError(
                f"store {root_s!r}: unknown scheme; give a local directory such as .ctflow or "
                f"/data/ctflow-store, or an object store: {', '.join(s + '://bucket/prefix' for s in REMOTE_SCHEMES)}"
            )
        self.root = Path(root_s.removeprefix("file://")).expanduser().resolve()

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

    def verify(self, task: str, key: str) -> list[str]:
        """Files whose checksum differs from meta.json (empty when intact)."""
        meta = self.meta(task, key)
        if meta is None:
            return ["meta.json"]
        base = self.entry_path(task, key)
        bad = []
        for rel, digest in meta.get("checksums", {}).items():
            p = base / rel
            if not p.is_file() or file_sha256(p) != digest.removeprefix("sha256:"):
                bad.append(rel)
        bad += self._extra_files(base, meta)
        return bad

    def quick_check(self, task: str, key: str, meta: dict[str, Any] | None = None) -> list[str]:
        """Files missing or of the wrong size (stat only: no data is read).

        ``meta``: the entry's metadata, when the caller has already read it.
        """
        meta = meta if meta is not None else self.meta(task, key)
        if meta is None:
            return ["meta.json"]
        base = self.entry_path(task, key)
        sizes = meta.get("sizes", {})
        bad = []
        for rel in meta.get("checksums", {}):
            try:
                size = (base / rel).stat().st_size
            except OSError:
                bad.append(rel)
                continue
            if rel in sizes and size != sizes[rel]:
                bad.append(rel)
        return bad

    @staticmethod
    def _extra_files(base: Path, meta: dict[str, Any]) -> list[str]:
        known = set(meta.get("checksums", {})) | {META}
        return sorted(p.relative_to(base).as_posix() for p in base.rglob("*")
                      if p.is_file() and p.relative_to(base).as_posix() not in known)

    def quarantine(self, task: str, key: str, reason: str) -> Path | None:
        """Move a corrupt entry out of the way (to ``<store>/corrupt/``), so it is recomputed."""
        src = self.entry_path(task, key)
        if not src.exists():
            return None
        dest = self.root / "corrupt" / f"{task}-{key}-{uuid.uuid4().hex[:6]}"
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.rename(src, dest)
        atomic_write_text(dest.with_suffix(".json"), json.dumps({"task": task, "key": key, "reason": reason,
                                                                 "time": now_iso()}))
        return dest

    # writing
    def lock(self, task: str, key: str) -> Lock:
        return Lock(self.lock_path(task, key))

    def begin(self, task: str, key: str) -> Path:
        tmp = self.root / task / f".tmp-{key}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir(parents=True)
        return tmp

    def abort(self, tmp: Path) -> None:
        shutil.rmtree(tmp, ignore_errors=True)

    def commit(self, task: str, key: str, tmp: Path, meta: dict[str, Any], *, replace: bool = False) -> Path:
        """Checksum ``tmp``, write its meta.json last, and rename it into place.

        The caller holds the entry's lock.
        """
        checksums: dict[str, str] = {}
        sizes: dict[str, int] = {}
        for p in sorted(tmp.rglob("*")):
            if p.is_file() and p.name != META:
                rel = p.relative_to(tmp).as_posix()
                checksums[rel] = "sha256:" + file_sha256(p)
                sizes[rel] = p.stat().st_size
        meta = dict(meta, format=META_FORMAT, task=task, key=key, checksums=checksums, sizes=sizes,
                    size_bytes=sum(sizes.values()), committed=now_iso())
        atomic_write_text(tmp / META, json.dumps(meta, indent=1, sort_keys=True))
        _fsync_dir(tmp)
        final = self.entry_path(task, key)
        if final.exists():
            if self.has(task, key) and not replace:
                self.abort(tmp)
                return final
            trash = final.with_name(f".trash-{key}-{uuid.uuid4().hex[:8]}")
            os.rename(final, trash)
            os.rename(tmp, final)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.rename(tmp, final)
        _fsync_dir(final.parent)
        return final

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

    def _remove_entry(self, task: str, key: str) -> None:
        """Remove a committed entry (the caller holds its lock): invalid at once, then gone."""
        path = self.entry_path(task, key)
        trash = path.with_name(f".trash-{key}-{uuid.uuid4().hex[:8]}")
        os.rename(path, trash)
        shutil.rmtree(trash, ignore_errors=True)

    def _remove_leftovers(self, dry_run: bool) -> int:
        """Remove what killed runs left: temporary entries with no live lock, and stale locks."""
        leftovers = 0
        if self.root.is_dir():
            for d in self.root.iterdir():
                if not d.is_dir() or d.name in RESERVED:
                    continue
                for p in d.iterdir():
                    if p.name.startswith((".tmp-", ".trash-")):
                        key = p.name.split("-")[1]
                        lp = self.lock_path(d.name, key)
                        if not lp.exists() or Lock.is_stale(lp)[0]:
                            leftovers += 1
                            if not dry_run:
                                shutil.rmtree(p, ignore_errors=True)
            locks = self.root / "locks"
            if locks.is_dir():
                for lp in locks.glob("*.lock"):
                    if Lock.is_stale(lp)[0]:
                        leftovers += 1
                        if not dry_run:
                            with contextlib.suppress(FileNotFoundError):
                                lp.unlink()
        return leftovers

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
