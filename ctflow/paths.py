"""Store locations that may be local directories or object-store prefixes.

A local store's paths are :class:`pathlib.Path`; an object store's (``s3://``)
are :class:`upath.UPath`, which offer the same ``/``, ``read_text``,
``write_text``, ``exists`` and ``iterdir``, and whose ``str()`` is a URL that
zarr and fsspec open directly (chunks go straight to the object store).

What needs a real file -- meshio, numpy's ``.npz``, an external solver's
working directory -- goes through :func:`local_file`, :func:`local_copy` and
:func:`local_dir`, which are plain pass-throughs for local paths and stage
through a temporary directory for remote ones.
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

#: URL schemes of object stores ctflow supports (through fsspec)
REMOTE_SCHEMES = ("s3",)


def is_remote(path: Any) -> bool:
    """Whether ``path`` is an object-store location (a UPath or a URL string)."""
    if isinstance(path, str):
        return path.split("://", 1)[0] in REMOTE_SCHEMES if "://" in path else False
    return getattr(path, "protocol", "") in REMOTE_SCHEMES


def as_path(location: Any):
    """A Path for a local location, a UPath (listings uncached) for an object-store URL."""
    if is_remote(location):
        if not isinstance(location, str):
            return location
        from upath import UPath

        # other processes write the store: never trust a cached listing
        return UPath(location, use_listings_cache=False)
    return Path(str(location).removeprefix("file://"))


def rmtree(path: Any) -> None:
    """Remove a directory or prefix and all below it; silent when absent."""
    if is_remote(path):
        with contextlib.suppress(FileNotFoundError):
            path.fs.rm(path.path, recursive=True)
    else:
        shutil.rmtree(path, ignore_errors=True)


@contextlib.contextmanager
def local_file(path: Any) -> Iterator[Path]:
    """A local file to write that ends up at ``path`` (uploaded on success)."""
    if not is_remote(path):
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        yield Path(path)
        return
    with tempfile.TemporaryDirectory(prefix="ctflow-up-") as tmp:
        local = Path(tmp) / path.name
        yield local
        path.fs.put_file(str(local), path.path)


@contextlib.contextmanager
def local_copy(path: Any) -> Iterator[Path]:
    """A local file with the content of ``path`` (downloaded when remote)."""
    if not is_remote(path):
        yield Path(path)
        return
    with tempfile.TemporaryDirectory(prefix="ctflow-down-") as tmp:
        local = Path(tmp) / path.name
        path.fs.get_file(path.path, str(local))
        yield local


@contextlib.contextmanager
def local_dir(path: Any) -> Iterator[Path]:
    """A local working directory whose files end up under ``path`` (uploaded on success)."""
    if not is_remote(path):
        Path(path).mkdir(parents=True, exist_ok=True)
        yield Path(path)
        return
    with tempfile.TemporaryDirectory(prefix="ctflow-work-") as tmp:
        yield Path(tmp)
        for f in sorted(Path(tmp).rglob("*")):
            if f.is_file():
                path.fs.put_file(str(f), f"{path.path}/{f.relative_to(tmp).as_posix()}")


def copy_tree(src: Any, dest: Path) -> None:
    """Copy a directory or prefix to a new local directory."""
    if is_remote(src):
        dest.mkdir(parents=True)
        for name in src.fs.find(src.path):
            rel = name[len(src.path.rstrip("/")) + 1:]
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            src.fs.get_file(name, str(dest / rel))
    else:
        shutil.copytree(src, dest)
