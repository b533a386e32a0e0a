"""The artifact store on an object store (``s3://bucket/prefix``), through fsspec.

An object store has no atomic rename and no ``O_EXCL``, but each PUT is
atomic and S3 offers conditional writes (``If-None-Match: *`` to create only,
``If-Match: <etag>`` to replace or delete only what one last saw). So:

* **Commit:** an entry is written in place, under its lock -- zarr chunks go
  straight to ``<prefix>/<task>/<key>/`` from the workers -- and it exists only
  once its ``meta.json`` is published, last, in one PUT. A run killed before
  that leaves objects without a ``meta.json``: no entry, which the next
  writer clears before it starts and ``gc`` removes.
* **Checksums** are the objects' ETags and sizes, read from one listing, so
  ``verify`` needs no download and a changed, truncated or missing object is
  found.
* **Locks** are objects with a lease: created with ``If-None-Match: *``,
  renewed every :data:`~ctflow.locks.HEARTBEAT_S` seconds with ``If-Match``
  on their last ETag, stale when not renewed for
  :data:`~ctflow.locks.STALE_AFTER_S` (by the store's clock) or when their
  process is gone (same host); a stale lock is deleted with ``If-Match``, so
  of two processes that find it stale only one takes it over.

Credentials and the endpoint come from the usual AWS settings (environment,
``~/.aws``), which every worker reads as well; for example
``AWS_ENDPOINT_URL=http://minio:9000`` for an S3-compatible server.
"""

from __future__ import annotations

import contextlib
import json
import uuid
from typing import Any

from .errors import StoreError
from .locks import ObjectLock, now_iso
from .paths import as_path, rmtree
from .store import META, META_FORMAT, RESERVED, Store

__all__ = ["ObjectStore"]


class ObjectStore(Store):
    """A store under an object-store prefix (see the module docstring)."""

    def __init__(self, root):
        try:
            self.root = as_path(root)
            self.fs = self.root.fs
        except (ImportError, ValueError) as e:
            raise StoreError(f"store {str(root)!r}: cannot open the object store ({e}); "
                             "the s3:// scheme needs the s3 extra: pip install 'ctflow[s3]'") from e

    def _listing(self, base) -> dict[str, dict[str, Any]]:
        """``{relative name: info}`` of every object under ``base``."""
        prefix = base.path.rstrip("/") + "/"
        try:
            found = self.fs.find(base.path, detail=True)
        except FileNotFoundError:
            return {}
        return {name[len(prefix):]: info for name, info in found.items() if name.startswith(prefix)}

    # reading
    def verify(self, task: str, key: str) -> list[str]:
        """Objects whose ETag or size differs from meta.json, missing ones, and unknown ones."""
        meta = self.meta(task, key)
        if meta is None:
            return ["meta.json"]
        listing = self._listing(self.entry_path(task, key))
        sizes = meta.get("sizes", {})
        bad = []
        for rel, digest in meta.get("checksums", {}).items():
            info = listing.get(rel)
            if (info is None or digest != "etag:" + str(info.get("ETag", "")).strip('"')
                    or info.get("size") != sizes.get(rel, info.get("size"))):
                bad.append(rel)
        known = set(meta.get("checksums", {})) | {META}
        bad += sorted(rel for rel in listing if rel not in known)
        return bad

    def quick_check(self, task: str, key: str, meta: dict[str, Any] | None = None) -> list[str]:
        """Objects missing or of the wrong size, from one listing (no data is read)."""
        meta = meta if meta is not None else self.meta(task, key)
        if meta is None:
            return ["meta.json"]
        listing = self._listing(self.entry_path(task, key))
        sizes = meta.get("sizes", {})
        return [rel for rel in meta.get("checksums", {})
                if rel not in listing or (rel in sizes and listing[rel].get("size") != sizes[rel])]

    def quarantine(self, task: str, key: str, reason: str):
        """Withdraw a corrupt entry (its meta.json goes first), noting why under ``corrupt/``."""
        entry = self.entry_path(task, key)
        if self.meta(task, key) is None:
            return None
        note = self.root / "corrupt" / f"{task}-{key}-{uuid.uuid4().hex[:6]}.json"
        note.write_text(json.dumps({"task": task, "key": key, "reason": reason, "time": now_iso(),
                                    "objects": sorted(self._listing(entry))}))
        with contextlib.suppress(FileNotFoundError):
            (entry / META).unlink()
        return note

    # writing
    def lock(self, task: str, key: str) -> ObjectLock:
        return ObjectLock(self.fs, self.lock_path(task, key))

    def begin(self, task: str, key: str):
        """The entry's own prefix, emptied: written in place under the lock, published by meta.json.

        With ``--force`` an existing entry is withdrawn here, before the stage
        runs (an object store cannot swap two prefixes atomically).
        """
        entry = self.entry_path(task, key)
        with contextlib.suppress(FileNotFoundError):
            (entry / META).unlink()
        rmtree(entry)
        return entry

    def abort(self, tmp) -> None:
        rmtree(tmp)

    def commit(self, task: str, key: str, tmp, meta: dict[str, Any], *, replace: bool = False):
        """Record every object's ETag and size, then publish meta.json (one PUT: the commit)."""
        listing = self._listing(tmp)
        listing.pop(META, None)
        checksums = {rel: "etag:" + str(info.get("ETag", "")).strip('"') for rel, info in sorted(listing.items())}
        sizes = {rel: int(info.get("size", 0)) for rel, info in sorted(listing.items())}
        meta = dict(meta, format=META_FORMAT, task=task, key=key, checksums=checksums, sizes=sizes,
                    size_bytes=sum(sizes.values()), committed=now_iso())
        (tmp / META).write_text(json.dumps(meta, indent=1, sort_keys=True))
        return tmp

    # gc
    def _remove_entry(self, task: str, key: str) -> None:
        entry = self.entry_path(task, key)
        with contextlib.suppress(FileNotFoundError):
            (entry / META).unlink()
        rmtree(entry)

    def _remove_leftovers(self, dry_run: bool) -> int:
        """Prefixes without a meta.json and without a live lock; stale locks."""
        leftovers = 0
        if not self.root.is_dir():
            return 0
        for d in self.root.iterdir():
            if not d.is_dir() or d.name in RESERVED:
                continue
            for p in d.iterdir():
                if self.meta(d.name, p.name) is not None:
                    continue
                lock = self.lock(d.name, p.name)
                if lock.holder() is None or lock.is_stale()[0]:
                    leftovers += 1
                    if not dry_run:
                        rmtree(p)
        locks = self.root / "locks"
        if locks.is_dir():
            for lp in locks.glob("*.lock"):
                lock = ObjectLock(self.fs, lp)
                stale, _why, etag = lock.is_stale()
                if stale and etag is not None:
                    leftovers += 1
                    if not dry_run:
                        lock._break(etag)
        return leftovers
