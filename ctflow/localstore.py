"""The store in a local (or shared) directory: temporary directories renamed into place.

An entry is written into ``<task>/.tmp-<key>-<id>/``, checksummed (sha256),
its ``meta.json`` written last with fsync, and the directory renamed into
place, so an entry without a valid ``meta.json`` never exists. A run killed at
any point leaves at most a temporary directory and a stale lock, which the next
run ignores and ``gc`` removes.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

from .errors import StoreError
from .locks import FileLock, now_iso
from .store import META, META_FORMAT, RESERVED, Store, atomic_write_text, file_sha256, fsync_dir

__all__ = ["LocalStore"]


class LocalStore(Store):
    """A store rooted at a local directory."""

    def __init__(self, root: str | Path):
        root_s = str(root)
        if "://" in root_s and not root_s.startswith("file://"):
            from .paths import REMOTE_SCHEMES

            raise StoreError(
                f"store {root_s!r}: unknown scheme; give a local directory such as .ctflow or "
                f"/data/ctflow-store, or an object store: {', '.join(s + '://bucket/prefix' for s in REMOTE_SCHEMES)}"
            )
        self.root = Path(root_s.removeprefix("file://")).expanduser().resolve()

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
    def lock(self, task: str, key: str) -> FileLock:
        return FileLock(self.lock_path(task, key))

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
        fsync_dir(tmp)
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
        fsync_dir(final.parent)
        return final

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
                        if not lp.exists() or FileLock.is_stale(lp)[0]:
                            leftovers += 1
                            if not dry_run:
                                shutil.rmtree(p, ignore_errors=True)
            locks = self.root / "locks"
            if locks.is_dir():
                for lp in locks.glob("*.lock"):
                    if FileLock.is_stale(lp)[0]:
                        leftovers += 1
                        if not dry_run:
                            with contextlib.suppress(FileNotFoundError):
                                lp.unlink()
        return leftovers
