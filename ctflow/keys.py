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
import os
import sys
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
#
# Parsing and unparsing the sources costs tens of milliseconds per module, so a
# file's digest and imports are cached by its path, size, modification and
# change times and inode: in memory for this process, and in
# ``code-versions.json`` under the user's cache directory
# (``$CTFLOW_CACHE_DIR``, else ``$XDG_CACHE_HOME/ctflow``, else
# ``~/.cache/ctflow``) for the next one. Any edit of a file changes its stat,
# so it is parsed again; an unchanged file never is. Module files are found
# from their package's directory, without importing anything.

CODE_CACHE_TAG = "ctflow.code-cache/3"  # 2: lazy_module("...") calls count as imports; 3: descriptions are docs
CODE_CACHE_FILE = "code-versions.json"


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

    def visit_Call(self, node):
        """A field's ``description="..."`` is documentation, as a docstring is: it never changes a result."""
        self.generic_visit(node)
        node.keywords = [k for k in node.keywords if not (k.arg == "description" and _is_text(k.value))]
        return node

    def visit_AnnAssign(self, node):
        """``x: T = Field(d)`` is ``x: T = d`` (and ``Field()`` no default), so adding a description to a
        plain default changes nothing either."""
        self.generic_visit(node)
        v = node.value
        if (isinstance(v, ast.Call) and isinstance(v.func, ast.Name) and v.func.id == "Field"
                and not v.keywords and len(v.args) <= 1):
            node.value = v.args[0] if v.args else None
        return node


def _is_text(node) -> bool:
    return (isinstance(node, ast.Constant) and isinstance(node.value, str)) or isinstance(node, ast.JoinedStr)


def normalised_source(source: str) -> str:
    """Source text with comments, docstrings and formatting removed."""
    tree = _StripDocstrings().visit(ast.parse(source))
    return ast.unparse(tree)


def cache_dir() -> Path:
    """The user's cache directory for ctflow (code versions)."""
    if os.environ.get("CTFLOW_CACHE_DIR"):
        return Path(os.environ["CTFLOW_CACHE_DIR"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or "~/.cache"
    return Path(base).expanduser() / "ctflow"


def _package_root(name: str) -> str:
    # the stages' own package ("ctflow.tasks" for the built-ins, the top-level
    # package for a plugin); the engine's modules are not part of a code version
    parts = name.split(".")
    if parts[:2] == ["ctflow", "tasks"]:
        return "ctflow.tasks"
    return parts[0]


def _root_dirs(root: str) -> tuple[Path, ...]:
    """The directories of package ``root`` (several for a namespace package)."""
    mod = sys.modules.get(root)
    locations = getattr(mod, "__path__", None) if mod is not None else None
    if locations is None:
        try:
            spec = importlib.util.find_spec(root)
        except (ImportError, ValueError):
            return ()
        if spec is None:
            return ()
        if not spec.submodule_search_locations:  # a plain module: its own directory
            return (Path(spec.origin).parent,) if spec.origin and spec.origin.endswith(".py") else ()
        locations = spec.submodule_search_locations
    return tuple(Path(p) for p in locations)


def _module_file(name: str) -> Path | None:
    """The source file of module ``name`` inside its package root, found without importing it."""
    mod = sys.modules.get(name)
    if mod is not None and getattr(mod, "__file__", None):
        return Path(mod.__file__)
    root = _package_root(name)
    if name == root or "." not in name:
        mod_dirs = _root_dirs(root)
        candidates = [d / "__init__.py" for d in mod_dirs] + [d / f"{name}.py" for d in mod_dirs]
    else:
        rel = name[len(root) + 1:].split(".")
        candidates = []
        for d in _root_dirs(root):
            base = d.joinpath(*rel[:-1])
            candidates += [base / f"{rel[-1]}.py", base / rel[-1] / "__init__.py"]
    for path in candidates:
        if path.is_file():
            return path
    return None


#: the name of the call that binds a module imported on first use (``tasks/_lazy.py``'s): its
#: string argument is one of the module's imports, and its code is part of the code version
LAZY_IMPORT = "lazy_module"


def _imports(tree: ast.Module, module: str, is_package: bool) -> tuple[list[str], list[str]]:
    """What ``module`` imports: (modules, names that may be submodules), absolute."""
    package = module if is_package else module.rpartition(".")[0]
    modules: set[str] = set()
    maybe: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            modules.update(alias.name for alias in node.names)
        elif (isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", None)) == LAZY_IMPORT
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            modules.add(node.args[0].value)  # a lazy import (SPEC 1): lazy_module("pkg.module")
        elif isinstance(node, ast.ImportFrom):
            try:
                target = importlib.util.resolve_name("." * node.level + (node.module or ""), package)
            except ImportError:
                continue
            modules.add(target)
            maybe.update(f"{target}.{alias.name}" for alias in node.names)  # "from pkg import submodule"
    return sorted(modules), sorted(maybe - modules)


class _CodeCache:
    """Each source file's digest and imports, by its stat (see above)."""

    def __init__(self) -> None:
        self.entries: dict[str, dict[str, Any]] | None = None
        self.dirty = False

    @property
    def path(self) -> Path:
        return cache_dir() / CODE_CACHE_FILE

    def _load(self) -> dict[str, dict[str, Any]]:
        if self.entries is None:
            self.entries = {}
            try:
                doc = json.loads(self.path.read_text(encoding="utf-8"))
                if doc.get("tag") == CODE_CACHE_TAG and isinstance(doc.get("files"), dict):
                    self.entries = doc["files"]
            except (OSError, ValueError, AttributeError):
                pass
        return self.entries

    def file(self, path: Path, module: str) -> dict[str, Any]:
        st = path.stat()
        stamp = [st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino]
        entries = self._load()
        hit = entries.get(str(path))
        if hit is not None and hit.get("stat") == stamp and hit.get("module") == module:
            return hit
        source = path.read_text(encoding="utf-8")
        tree = ast.parse(source)
        modules, maybe = _imports(tree, module, path.name == "__init__.py")
        entry = {"stat": stamp, "module": module,
                 "digest": hashlib.sha256(normalised_source(source).encode()).hexdigest(),
                 "imports": modules, "maybe": maybe}
        entries[str(path)] = entry
        self.dirty = True
        return entry

    def save(self) -> None:
        """Write the cache (temporary file, then rename); an unwritable cache is skipped."""
        if not self.dirty or self.entries is None:
            return
        path = self.path
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            tmp.write_text(json.dumps({"tag": CODE_CACHE_TAG, "files": self.entries}, separators=(",", ":")),
                           encoding="utf-8")
            os.replace(tmp, path)
            self.dirty = False
        except OSError:
            pass


_CODE_CACHE = _CodeCache()


def module_closure(name: str) -> dict[str, str]:
    """Digest of ``name`` and of every same-package module it imports."""
    root = _package_root(name)
    inside = lambda mod: mod == root or mod.startswith(root + ".")  # noqa: E731
    seen: dict[str, str] = {}
    todo = [name]
    while todo:
        mod = todo.pop()
        if mod in seen:
            continue
        path = _module_file(mod)
        if path is None or path.suffix != ".py":
            continue
        entry = _CODE_CACHE.file(path, mod)
        seen[mod] = entry["digest"]
        todo.extend(m for m in entry["imports"] if inside(m) and m != mod)
        todo.extend(m for m in entry["maybe"] if inside(m) and m != mod and _module_file(m) is not None)
    _CODE_CACHE.save()
    return seen


def code_version(version: str, module: str) -> str:
    """``"<version>+<sha256[:16]>"`` over the module closure's normalised sources."""
    closure = module_closure(module)
    return f"{version}+{hash_struct(['ctflow.code/1', closure])[:16]}"
