"""MkDocs hooks: the stage reference, generated from the code at build time.

Every registered task (``ctflow.registry``, through its entry points) gets a
page ``reference/<task>.md`` listing its ``Params`` fields and those of the
models nested in them (``[stages.fe.load]``), each with its type, default,
bounds and description, read from the pydantic models; ``reference/workflow.md``
does the same for the engine's ``[workflow]`` table. Nothing of it is checked in,
so it cannot drift from the code.

The hook also completes the nav: the reference pages, and every
``docs/design/*.md`` and ``docs/benchmarks/*.md`` not already listed under
"Design notes" and "Benchmarks" (pages that others add join the site without
an edit here). The home page is the README (``index.md``, its ``docs/`` links
made relative). ``mkdocs build --strict``
then fails on any warning.

:func:`field_rows` and :func:`missing_descriptions` are what the tests use.
"""

from __future__ import annotations

import enum
import json
import types
import typing
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from pydantic import BaseModel
from pydantic_core import PydanticUndefined

DOCS = Path(__file__).resolve().parent
REFERENCE = "reference"
DESIGN_SECTION = "Design notes"
REFERENCE_SECTION = "Stage reference"
#: the built-in stages in the order they run; other registered tasks follow, by name
PIPELINE = ("simulate", "load", "preprocess", "reconstruct", "segment", "surface", "hexmesh", "fem")
BENCHMARK_SECTION = "Benchmarks"


# ------------------------------------------------------------------ reading the models


def _models_in(annotation: Any) -> Iterator[type[BaseModel]]:
    """The pydantic models an annotation holds: itself, or inside unions, tuples, lists, dicts."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        yield annotation
        return
    for arg in typing.get_args(annotation):
        yield from _models_in(arg)


def type_name(annotation: Any) -> str:
    """A field's type as a reader writes it in TOML terms: ``"3d" | "2d"``, ``float | None``."""
    if annotation is type(None) or annotation is None:
        return "None"
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is typing.Literal:
        return " | ".join(f'"{a}"' if isinstance(a, str) else repr(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        return " | ".join(type_name(a) for a in args)
    if origin is typing.Annotated:
        return type_name(args[0])
    if origin in (tuple, list, set, frozenset):
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            return f"list[{type_name(args[0])}]"
        if origin is tuple and args:
            return f"[{', '.join(type_name(a) for a in args)}]"
        return f"list[{', '.join(type_name(a) for a in args)}]" if args else "list"
    if origin is dict:
        return f"table[{', '.join(type_name(a) for a in args)}]" if args else "table"
    if isinstance(annotation, type):
        if issubclass(annotation, BaseModel):
            return f"table ({annotation.__name__})"
        if issubclass(annotation, enum.Enum):
            return " | ".join(repr(m.value) for m in annotation)
        return {"str": "str", "int": "int", "float": "float", "bool": "bool"}.get(annotation.__name__,
                                                                                annotation.__name__)
    return str(annotation).replace("typing.", "")


_BOUNDS = (("ge", "≥"), ("gt", ">"), ("le", "≤"), ("lt", "<"), ("min_length", "length ≥"),
           ("max_length", "length ≤"), ("multiple_of", "multiple of"))


def bounds(field: Any) -> str:
    """The field's constraints (``ge``, ``lt``, lengths...), from its metadata, as ``≥ 0, < 1``."""
    out = []
    for item in field.metadata:
        for attr, sign in _BOUNDS:
            value = getattr(item, attr, None)
            if value is not None:
                out.append(f"{sign} {value:g}" if isinstance(value, float) else f"{sign} {value}")
    return ", ".join(out)


def _plain(value: Any) -> Any:
    if isinstance(value, BaseModel):
        return value.model_dump(mode="json")
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def default(field: Any) -> str:
    """The field's default as TOML would write it; ``required`` where there is none."""
    if field.default_factory is not None:
        try:
            value = field.default_factory()
        except TypeError:  # a factory that takes the validated data
            return "(computed)"
    elif field.default is PydanticUndefined:
        return "required"
    else:
        value = field.default
    value = _plain(value)
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    try:
        return json.dumps(value, ensure_ascii=False)
    except TypeError:
        return repr(value)


def _shape(annotation: Any, model: type[BaseModel]) -> str:
    """How ``model`` sits in ``annotation``: "one" table, a "list" of them, a "dict" of them by name, or "one or list"."""
    found: set[str] = set()

    def look(a: Any, inside: str) -> None:
        if a is model:
            found.add(inside)
            return
        origin = typing.get_origin(a)
        kind = "list" if origin in (tuple, list, set, frozenset) else "dict" if origin is dict else inside
        for i, arg in enumerate(typing.get_args(a)):
            if origin is dict and i == 0:
                continue
            look(arg, kind)

    look(annotation, "one")
    if found == {"one", "list"}:
        return "one or list"
    return found.pop() if len(found) == 1 else "one"


def field_rows(model: type[BaseModel], prefix: str = "") -> Iterator[tuple[str, type[BaseModel], str, Any]]:
    """``(dotted key, model, name, FieldInfo)`` for every field of ``model`` and of the models nested in it.

    A nested model's fields follow its own field, under its dotted key (``load.fix.set``; a table of
    tables by name, such as ``materials``, adds no level: ``materials.E``); a model met twice on one
    path (a recursive model) is not entered again.
    """
    for key, m, name, f, _table in _walk(model, prefix, "", (model,)):
        yield key, m, name, f


def _walk(m: type[BaseModel], pre: str, table: str, path: tuple[type, ...]):
    """As :func:`field_rows`, with the TOML table (``load.fix``, ``materials.SET``) that holds each field."""
    for name, f in m.model_fields.items():
        key = f"{pre}{name}"
        yield key, m, name, f, table
        for sub in dict.fromkeys(_models_in(f.annotation)):
            if sub in path:
                continue
            shape = _shape(f.annotation, sub)
            sub_table = f"{table}.{name}".lstrip(".") + (".SET" if shape == "dict" else "")
            yield from _walk(sub, f"{key}.", sub_table, (*path, sub))


def missing_descriptions(model: type[BaseModel], prefix: str) -> list[str]:
    """The dotted keys (``prefix.key``) of every field, nested ones included, with no description."""
    return [key for key, _m, _n, f in field_rows(model, f"{prefix}.") if not (f.description or "").strip()]


# ------------------------------------------------------------------ writing the pages


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _code(text: str) -> str:
    return f"`{text}`" if text else ""


_SHAPE_NOTE = {
    "one": "a table: its own header, or inline as `{name} = {{ ... }}`",
    "list": "a list of tables: `{name} = [{{ ... }}, ...]`, or `[[...]]` headers",
    "one or list": "a table, or a list of them: `{name} = {{ ... }}` or `{name} = [{{ ... }}, ...]`",
    "dict": "a table of tables, one per name (SET): `[stages.NAME.{name}.SET]`, or inline as `{name} = {{ SET = {{ ... }} }}`",
}


def model_table(model: type[BaseModel], prefix: str) -> str:
    """Markdown tables of a model's fields: the top-level ones, then one per nested table, under its TOML header."""
    sections: dict[tuple[str, type[BaseModel]], list[str]] = {}
    notes: dict[tuple[str, type[BaseModel]], str] = {}
    for _key, m, name, f, table in _walk(model, "", "", (model,)):
        row = (f"| `{name}` | {_code(_cell(type_name(f.annotation)))} | {_code(_cell(default(f)))} | "
               f"{_cell(bounds(f))} | {_cell(f.description or '**(no description)**')} |")
        sections.setdefault((table, m), []).append(row)
        for sub in _models_in(f.annotation):
            sub_table = f"{table}.{name}".lstrip(".")
            shape = _shape(f.annotation, sub)
            notes[(sub_table + (".SET" if shape == "dict" else ""), sub)] = _SHAPE_NOTE[shape].format(name=name)
    head = "| key | type | default | bounds | description |\n|---|---|---|---|---|\n"
    out = []
    for (table, m), rows in sections.items():
        if table:
            header = f"{prefix}.{table}" if prefix else table
            note = notes.get((table, m), "")
            out.append(f"### `[{header}]` ({m.__name__})\n\n{note[:1].upper()}{note[1:]}.\n")
        out.append(head + "\n".join(rows) + "\n")
    return "\n".join(out)


def _doc_first_line(obj: Any) -> str:
    doc = (getattr(obj, "__doc__", None) or "").strip()
    return doc.split("\n\n")[0].replace("\n", " ") if doc else ""


def stage_page(name: str) -> str:
    from ctflow.registry import get_task

    task = get_task(name)
    inputs = ", ".join(f"`{slot}` ({kind if isinstance(kind, str) else ' or '.join(kind)})"
                       for slot, kind in task.inputs.items()) or "none"
    optional = ", ".join(f"`{s}`" for s in task.optional_inputs)
    output = task.output if isinstance(task.output, str) else "depends on the parameters"
    lines = [
        f"# `{name}`",
        "",
        _cell(task.description or _doc_first_line(task.params)),
        "",
        f"- **module**: `{task.module}`, version `{task.version}`",
        f"- **inputs**: {inputs}" + (f"; optional: {optional}" if optional else ""),
        f"- **output**: `{output}`",
    ]
    if task.headline:
        lines.append(f"- **headline metrics**: {', '.join(f'`{h}`' for h in task.headline)}")
    if task.libraries:
        lines.append(f"- **libraries recorded with each artifact**: {', '.join(task.libraries)}")
    lines += [
        "",
        "Each key goes in the stage's table of the workflow file; a nested table may be written as its own",
        "header, `[stages.NAME.KEY]`, or inline. `ctflow run ... --set NAME.KEY=VALUE` overrides one.",
        "Unknown keys are errors (`extra = \"forbid\"`).",
        "",
        "## Parameters",
        "",
        model_table(task.params, "stages.NAME"),
        "",
        "_Generated from the code at build time (`docs/hooks.py`)._",
        "",
    ]
    return "\n".join(lines)


def workflow_page() -> str:
    from ctflow.config import WorkflowSection

    return "\n".join([
        "# The `[workflow]` table",
        "",
        "The engine's own table at the top of every workflow file. The stages' tables are",
        "`[stages.NAME]`, each with `task = \"...\"`, `input = \"UPSTREAM\"` or `inputs = { slot = \"UPSTREAM\" }`",
        "and the task's parameters (see the other pages of this reference).",
        "",
        model_table(WorkflowSection, "workflow"),
        "",
        "_Generated from the code at build time (`docs/hooks.py`)._",
        "",
    ])


def ordered(names: list[str]) -> list[str]:
    """The pipeline's stages first, in the order they run, then any other task by name."""
    return [n for n in PIPELINE if n in names] + sorted(n for n in names if n not in PIPELINE)


def reference_pages() -> dict[str, str]:
    """``{path under docs/: markdown}`` for the whole reference."""
    from ctflow.registry import get_task, known_tasks

    names = ordered(known_tasks())
    index = ["# Stage reference", "",
             "Every parameter of every registered stage, read from its pydantic `Params` model when the site",
             "is built. One line per stage:", "",
             "| task | what it does |", "|---|---|"]
    for n in names:
        index.append(f"| [`{n}`]({n}.md) | {_cell(get_task(n).description or _doc_first_line(get_task(n).params))} |")
    index += ["", "The engine's own table: [`[workflow]`](workflow.md).", ""]
    pages = {f"{REFERENCE}/index.md": "\n".join(index), f"{REFERENCE}/workflow.md": workflow_page()}
    for n in names:
        pages[f"{REFERENCE}/{n}.md"] = stage_page(n)
    return pages


# ------------------------------------------------------------------ the hooks


def _section(nav: list, title: str) -> list | None:
    for item in nav:
        if isinstance(item, dict) and title in item and isinstance(item[title], list):
            return item[title]
    return None


def _listed(entries: list) -> set[str]:
    out: set[str] = set()
    for item in entries:
        if isinstance(item, str):
            out.add(item)
        elif isinstance(item, dict):
            for v in item.values():
                out |= _listed(v) if isinstance(v, list) else {v}
    return out


def on_config(config, **kwargs):
    from ctflow.registry import known_tasks

    nav = config.nav
    if nav is None:
        return config
    reference = _section(nav, REFERENCE_SECTION)
    if reference is not None:
        listed = _listed(reference)
        for page in ["reference/index.md", "reference/workflow.md", *(f"reference/{n}.md" for n in ordered(known_tasks()))]:
            if page not in listed:
                reference.append(page)
    docs_dir = Path(config.docs_dir)
    for title, folder in ((DESIGN_SECTION, "design"), (BENCHMARK_SECTION, "benchmarks")):
        section = _section(nav, title)
        if section is None:
            continue
        listed = _listed(nav)
        for path in sorted((docs_dir / folder).glob("*.md")):
            rel = path.relative_to(docs_dir).as_posix()
            if rel not in listed:
                section.append(rel)
    return config


def home_page() -> str:
    """The README, as the site's home page: its links into ``docs/`` made relative to the site."""
    text = (DOCS.parent / "README.md").read_text()
    return text.replace("](docs/", "](")


def on_files(files, config, **kwargs):
    from mkdocs.structure.files import File

    pages = {"index.md": home_page(), **reference_pages()}
    for src_uri, content in pages.items():
        existing = files.get_file_from_path(src_uri)
        if existing is not None:
            files.remove(existing)
        files.append(File.generated(config, src_uri, content=content))
    return files
