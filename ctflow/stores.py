"""Open a store by its location: a local directory, or an object-store prefix (``s3://bucket/prefix``).

This is the one place that knows the store's implementations; the interface
(:class:`ctflow.store.Store`) knows none of them.
"""

from __future__ import annotations

from pathlib import Path

from .paths import is_remote
from .store import Store

__all__ = ["open_store"]


def open_store(location: str | Path) -> Store:
    """The store at ``location``.

    Examples
    --------
    >>> import tempfile
    >>> type(open_store(tempfile.mkdtemp())).__name__
    'LocalStore'
    """
    if is_remote(location):
        from .objstore import ObjectStore

        return ObjectStore(location)
    from .localstore import LocalStore

    return LocalStore(location)
