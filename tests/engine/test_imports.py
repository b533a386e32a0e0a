"""The structure drawn from the imports: no module of ctflow/ or tasks/ reaches itself again.

Every ``import`` counts, wherever it stands (top of a module, inside a function,
under ``if TYPE_CHECKING``): a lazy or typing-only import is still a dependency
a reader has to follow. ``from package import name`` is an edge to the submodule
``package.name`` where there is one, else to the package.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
#: import name -> directory of the project's own packages (as pyproject.toml maps them)
PACKAGES = {"ctflow.tasks": ROOT / "tasks", "ctflow": ROOT / "ctflow"}


def project_modules() -> dict[str, Path]:
    modules = {}
    for prefix, base in PACKAGES.items():
        for path in base.rglob("*.py"):
            rel = path.relative_to(base).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            if prefix == "ctflow" and parts[:1] == ["tasks"]:
                continue
            modules[".".join([prefix, *parts])] = path
    return modules


def imports_of(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in modules else mod for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in modules:  # "ctflow.tasks.kernels.spine.Spine" -> the module
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state and (c := visit(m)):
                return c
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (c := visit(n)):
            return c
    return None


def test_the_import_graph_has_no_cycle():
    modules = project_modules()
    assert {"ctflow.store", "ctflow.localstore", "ctflow.objstore", "ctflow.tasks.hexmesh",
            "ctflow.tasks.kernels.hextemplate.sweep"} <= set(modules)
    graph = {n: imports_of(n, p, modules) for n, p in modules.items()}
    assert "ctflow.store" in graph["ctflow.objstore"]  # the graph sees what it should
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_cycle_finder_finds_one():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_the_engine_imports_no_task():
    modules = project_modules()
    for name, path in modules.items():
        if not name.startswith("ctflow.tasks"):
            assert not any(m.startswith("ctflow.tasks") for m in imports_of(name, path, modules)), name


def test_the_store_interface_knows_no_implementation():
    modules = project_modules()
    assert imports_of("ctflow.store", modules["ctflow.store"], modules).isdisjoint(
        {"ctflow.localstore", "ctflow.objstore", "ctflow.stores"})


def test_modules_stay_small():
    """The house's size rules: no module of ctflow/ or tasks/ over 600 lines, no stage module over 400."""
    repo = Path(__file__).parents[2]
    big = {str(p.relative_to(repo)): n for p in [*repo.glob("ctflow/**/*.py"), *repo.glob("tasks/**/*.py")]
           if (n := len(p.read_text().splitlines())) > 600}
    assert not big, big
    stages = {p.name: n for p in repo.glob("tasks/*.py") if not p.name.startswith("_")
              if (n := len(p.read_text().splitlines())) > 400}
    assert not stages, stages
