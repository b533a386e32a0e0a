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
            while t and t not in modules:  # "ctflow.tasks.kernels.mesh.spine.Spine" -> the module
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
            "ctflow.tasks.kernels.mesh.hextemplate.sweep"} <= set(modules)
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


#: the kernels' rooms, in the order the pipeline runs (scikit-image's layout by domain)
KERNEL_ROOMS = ("io", "acquire", "recon", "segment", "surface", "mesh", "fem")


def test_the_kernels_are_grouped_by_domain():
    """tasks/kernels/ holds only its rooms; each room says what it offers and names every module it holds."""
    kernels = ROOT / "tasks" / "kernels"
    loose = sorted(p.name for p in kernels.glob("*.py") if p.name != "__init__.py")
    assert not loose, f"modules at the top of tasks/kernels/: {loose}; put each in one of {KERNEL_ROOMS}"
    rooms = sorted(p.name for p in kernels.iterdir() if (p / "__init__.py").exists())
    assert sorted(rooms) == sorted(KERNEL_ROOMS)
    for room in rooms:
        doc = ast.get_docstring(ast.parse((kernels / room / "__init__.py").read_text())) or ""
        held = sorted(p.stem for p in (kernels / room).glob("*.py") if p.stem != "__init__")
        held += sorted(p.name for p in (kernels / room).iterdir() if (p / "__init__.py").exists())
        assert doc, f"tasks/kernels/{room}/__init__.py has no docstring"
        assert [m for m in held if f"``{m}``" not in doc] == [], f"{room}'s docstring does not name all its modules"


def test_the_rooms_import_no_circle():
    """Between the kernels' rooms (and the stages and the chunked wrappers) the imports run one way."""
    modules = project_modules()

    def room(name):
        parts = name.split(".")
        if parts[:3] == ["ctflow", "tasks", "kernels"] and len(parts) > 3:
            return "kernels." + parts[3]
        return ".".join(parts[:3]) if parts[:2] == ["ctflow", "tasks"] else parts[0]

    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        here = room(name)
        graph.setdefault(here, set()).update(r for m in imports_of(name, path, modules) if (r := room(m)) != here)
    for r in list(graph):
        for m in graph[r]:
            graph.setdefault(m, set())
    cycle = find_cycle(graph)
    assert cycle is None, "rooms import each other in a circle: " + " -> ".join(cycle)
