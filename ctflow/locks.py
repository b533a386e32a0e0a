"""Exclusive locks on store entries, held by a lease: one for a local directory, one for an object store.

Both kinds work the same way. A lock is created only if it does not exist
(``O_EXCL`` on a file system, ``If-None-Match: *`` on an object store), and its
holder renews it every :data:`HEARTBEAT_S` seconds from a background thread. A
lock is stale when its holder's process is gone (same host) or when it has not
been renewed for :data:`STALE_AFTER_S` seconds (any host); a stale lock is
taken over without stealing one that was renewed meanwhile. Waiters poll, so a
second run waits for the first.

:class:`FileLock` (also ``Lock``): the lock file's mtime is its heartbeat.
:class:`ObjectLock`: an object whose ``LastModified`` (the store's clock) is its
renewal, renewed and deleted with ``If-Match`` on its last ETag.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import threading
import time
import uuid
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from .errors import LockTimeout

HEARTBEAT_S = 2.0
STALE_AFTER_S = 30.0

__all__ = ["HEARTBEAT_S", "STALE_AFTER_S", "FileLock", "Lock", "ObjectLock", "holder_process_gone", "now_iso"]


def now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def process_start(pid: int) -> float | None:
    """The start time of process ``pid`` on this host, or None when it is gone (or a zombie)."""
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
    start = process_start(int(info.get("pid", -1)))
    if start is None:
        return f"process {info.get('pid')} is gone"
    recorded = info.get("process_start")
    if recorded is not None and abs(start - recorded) > 1.0:
        return f"process {info.get('pid')} was restarted"
    return None


def _holder_fields() -> dict[str, Any]:
    return {"pid": os.getpid(), "host": socket.gethostname(), "process_start": process_start(os.getpid()),
            "since": now_iso()}


class _LeasedLock:
    """What both kinds share: the waiting loop, the renewal thread, the context manager.

    A kind supplies ``_try_create() -> bool``, ``_take_over() -> bool`` (break the lock
    when stale; whether it was), ``_holder_info() -> dict | None``, ``_renew() -> bool``
    (False: stop renewing) and ``_remove_own()``.
    """

    path: Any

    def __init__(self) -> None:
        self.token = uuid.uuid4().hex
        self.waited = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def acquire(self, timeout: float | None = None) -> None:
        start = time.monotonic()
        delay = 0.05
        while not self._try_create():
            if self._take_over():
                continue
            if timeout is not None and time.monotonic() - start > timeout:
                info = self._holder_info() or {}
                raise LockTimeout(f"{self.path}: held by pid {info.get('pid')} on {info.get('host')} "
                                  f"since {info.get('since')}; gave up after {timeout:.0f} s")
            time.sleep(delay)
            delay = min(delay * 1.5, 0.5)
        self.waited = time.monotonic() - start
        self._stop.clear()
        self._thread = threading.Thread(target=self._beat, name=f"ctflow-lock-{self.path.name}", daemon=True)
        self._thread.start()

    def _beat(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            if not self._renew():
                return

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self._remove_own()

    def __enter__(self):
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()


class FileLock(_LeasedLock):
    """A lock file on a local (or shared) file system; its mtime is its heartbeat."""

    def __init__(self, path: Path):
        super().__init__()
        self.path = path

    def _try_create(self) -> bool:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "w") as f:
            json.dump({"token": self.token, **_holder_fields()}, f)
            f.flush()
            os.fsync(f.fileno())
        return True

    @staticmethod
    def holder(path: Path) -> dict[str, Any] | None:
        """The lock file's content with its ``heartbeat_age`` (s), or None when there is none."""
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

    def _holder_info(self) -> dict[str, Any] | None:
        return self.holder(self.path)

    def _take_over(self) -> bool:
        if not self.is_stale(self.path)[0]:
            return False
        self._break()
        return True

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

    def _renew(self) -> bool:
        with contextlib.suppress(OSError):
            os.utime(self.path)
        return True

    def _remove_own(self) -> None:
        info = self.holder(self.path)
        if info and info.get("token") == self.token:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)


#: the local store's lock
Lock = FileLock

_PRECONDITION = (FileExistsError, OSError)


class ObjectLock(_LeasedLock):
    """A lock object on an object store (S3 conditional writes), with a lease."""

    def __init__(self, fs, path):
        super().__init__()
        self.fs = fs
        self.path = path
        self.bucket, self.key, _ = fs.split_path(path.path)
        self.etag: str | None = None

    def _body(self) -> bytes:
        return json.dumps({"token": self.token, **_holder_fields(), "renewed": time.time(),
                           "lease_s": STALE_AFTER_S}).encode()

    def _put(self, **condition) -> str:
        return self.fs.call_s3("put_object", Bucket=self.bucket, Key=self.key, Body=self._body(),
                               **condition)["ETag"]

    def _try_create(self) -> bool:
        try:
            self.etag = self._put(IfNoneMatch="*")
        except FileExistsError:
            return False
        return True

    def holder(self) -> tuple[dict[str, Any], str, float] | None:
        """The lock's content, ETag and age in seconds (by the store's clock), or None."""
        try:
            info = self.fs.info(self.path.path)
            body = json.loads(self.fs.cat_file(self.path.path))
        except (FileNotFoundError, ValueError):
            return None
        age = (datetime.now(UTC) - info["LastModified"]).total_seconds()
        return body, info["ETag"], age

    def is_stale(self) -> tuple[bool, str, str | None]:
        seen = self.holder()
        if seen is None:
            return False, "gone", None
        info, etag, age = seen
        gone = holder_process_gone(info)
        if gone:
            return True, gone, etag
        if age > STALE_AFTER_S:
            return True, f"no renewal for {age:.0f} s", etag
        return False, "held", etag

    def _holder_info(self) -> dict[str, Any] | None:
        seen = self.holder()
        return seen[0] if seen else None

    def _take_over(self) -> bool:
        stale, _why, etag = self.is_stale()
        if stale and etag is not None:
            self._break(etag)
            return True
        return False

    def _break(self, etag: str) -> None:
        # only if it is still the lock we judged stale: a renewal changes its ETag
        with contextlib.suppress(*_PRECONDITION):
            self.fs.call_s3("delete_object", Bucket=self.bucket, Key=self.key, IfMatch=etag)

    def _renew(self) -> bool:
        try:
            self.etag = self._put(IfMatch=self.etag)
        except _PRECONDITION:
            return False  # taken over after a lapse: nothing of ours to renew
        except Exception:  # the store unreachable for a moment: try again at the next beat
            return True
        return True

    def _remove_own(self) -> None:
        if self.etag is not None:
            with contextlib.suppress(*_PRECONDITION):
                self.fs.call_s3("delete_object", Bucket=self.bucket, Key=self.key, IfMatch=self.etag)
