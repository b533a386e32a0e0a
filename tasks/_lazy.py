"""Modules imported on first use, so that loading a workflow (params, kinds, keys) imports no heavy library.

``readers = lazy_module("ctflow.tasks.kernels.io.readers")`` binds a stand-in that
imports the module the first time one of its attributes is read (the pattern
of scientific Python's SPEC 1, as in scikit-image's lazy loading).
"""

from __future__ import annotations

import importlib
from types import ModuleType


class _LazyModule:
    __slots__ = ("_name", "_module")

    def __init__(self, name: str):
        self._name = name
        self._module: ModuleType | None = None

    def __getattr__(self, attr: str):
        if self._module is None:
            self._module = importlib.import_module(self._name)
        return getattr(self._module, attr)

    def __repr__(self) -> str:
        return f"<module {self._name!r} ({'loaded' if self._module is not None else 'not loaded yet'})>"


def lazy_module(name: str):
    """A stand-in for module ``name`` (absolute) that imports it on first attribute access."""
    return _LazyModule(name)
