"""Canonical, tagged cache keys.

A stage's key is the sha256 of a tagged structure::

    ["ctflow.stage/1", task_name, code_version, params, {slot: input_key}, extra]

serialised as canonical JSON (sorted keys, no whitespace, floats in their
shortest repr), so that ``0.30`` and ``0.3`` give the same key. Computing a key
never reads artifact data: inputs enter only through their own keys.

The code version of a task is its declared version plus the sha256 of its
module's source with comments and docstrings stripped through the AST, and of
every module of the same package that it imports (recursively), so that
editing a helper module invalidates the stage but editing a docstring does not.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
import json
import math
import sys
from functools import cache
from pathlib import Path
from typing import Any

KEY_TAG = "ctflow.stage/1"


def canonical(obj: Any) -> Any:
    """Return a JSON-ready canonical form of ``obj`` (tuples become lists)."""
    if isinstance(obj, dict):
        return {str(k): canonical(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [canonical(v) for v in obj]
    if isinstance(obj, float):
        if math.isnan(obj) or math.isinf(obj):
            return repr(obj)
        if obj.is_integer() and abs(obj) < 2**53:
            # 1.0 and 1 are the same parameter value
            return int(obj)
        return obj
    if isinstance(obj, (str, int, bool)) or obj is None:
        return obj
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot hash a value of type {type(obj).__name__}: {obj!r}")


def canonical_json(obj: Any) -> str:
    """Canonical JSON text of ``obj``: sorted keys, compact separators."""
    return json.dumps(canonical(obj), sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def hash_struct(obj: Any) -> str:
    """sha256 hex digest of the canonical JSON of a tagged structure."""
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()


def stage_key(
    task: str,
    code_version: str,
    params: dict[str, Any],
    inputs: dict[str, str],
    extra: dict[str, Any] | None = None,
) -> str:
    """The cache key of one stage: see the module docstring."""
    return key_of(key_parts(task, code_version, params, inputs, extra))


def key_parts(
    task: str,
    code_version: str,
    params: dict[str, Any],
    inputs: dict[str, str],
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The decoded parts of a key, as recorded in ``meta.json``."""
    return {
        "tag": KEY_TAG,
        "task": task,
        "code_version": code_version,
        "params": canonical(params),
        "inputs": dict(sorted(inputs.items())),
        "extra": canonical(extra or {}),
    }


def key_of(parts: dict[str, Any]) -> str:
    """The key that the decoded ``parts`` (of :func:`key_parts`) stand for."""
    return hash_struct([parts["tag"], parts["task"], parts["code_version"], parts["params"], parts["inputs"],
                        parts["extra"]])


# ---------------------------------------------------------------- code versions


class _StripDocstrings(ast.NodeTransformer):
    def _strip(self, node):
        self.generic_visit(node)
        body = getattr(node, "body", None)
        if (
            body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)
        ):
            node.body = body[1:] or [ast.Pass()]
        return node

    visit_Module = _strip
    visit_FunctionDef = _strip
    visit_AsyncFunctionDef = _strip
    visit_ClassDef = _strip


def normalised_source(source: str) -> str:
    """Source text with comments, docstrings and formatting removed."""
    tree = _StripDocstrings().visit(ast.parse(source))
    return ast.unparse(tree)


def _module_file(name: str) -> Path | None:
    mod = sys.modules.get(name)
    if mod is not None and getattr(mod, "__file__", None):
        return Path(mod.__file__)
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.origin or spec.origin in ("built-in", "frozen"):
        return None
    return Path(spec.origin)


def _local_imports(tree: ast.Module, module: str, package_root: str) -> set[str]:
    """Modules of ``package_root`` that ``module`` imports."""
    path = _module_file(module)
    package = module if path is not None and path.name == "__init__.py" else module.rpartition(".")[0]
    inside = lambda name: name == package_root or name.startswith(package_root + ".")  # noqa: E731
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names if inside(alias.name))
        elif isinstance(node, ast.ImportFrom):
            try:
                target = importlib.util.resolve_name("." * node.level + (node.module or ""), package)
            except ImportError:
                continue
            if not inside(target):
                continue
            found.add(target)
            for alias in node.names:  # "from pkg import submodule"
                sub = f"{target}.{alias.name}"
                if _module_file(sub) is not None:
                    found.add(sub)
    found.discard(module)
    return found


@cache
def _module_digest(name: str, mtime_ns: int) -> tuple[str, tuple[str, ...], str]:
    path = _module_file(name)
    assert path is not None
    source = path.read_text(encoding="utf-8")
    tree = ast.parse(source)
    return hashlib.sha256(normalised_source(source).encode()).hexdigest(), tuple(
        sorted(_local_imports(tree, name, _package_root(name)))
    ), str(path)


def _package_root(name: str) -> str:
    # the stages' own package ("ctflow.tasks" for the built-ins, the top-level
    # package for a plugin); the engine's modules are not part of a code version
    parts = name.split(".")
    if parts[:2] == ["ctflow", "tasks"]:
        return "ctflow.tasks"
    return parts[0]


def module_closure(name: str) -> dict[str, str]:
    """Digest of ``name`` and of every same-package module it imports."""
    seen: dict[str, str] = {}
    todo = [name]
    while todo:
        mod = todo.pop()
        if mod in seen:
            continue
        path = _module_file(mod)
        if path is None or path.suffix != ".py":
            continue
        digest, deps, _ = _module_digest(mod, path.stat().st_mtime_ns)
        seen[mod] = digest
        todo.extend(deps)
    return seen


def code_version(version: str, module: str) -> str:
    """``"<version>+<sha256[:16]>"`` over the module closure's normalised sources."""
    closure = module_closure(module)
    return f"{version}+{hash_struct(['ctflow.code/1', closure])[:16]}"
