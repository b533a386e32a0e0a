"""The benchmarks' pages on the docs site: each benchmark writes its own tables.

``write_markdown(name, title, rows, notes)`` writes ``docs/benchmarks/<name>.md``
with the command that made it, one markdown table per list of rows, and the
notes below; the page's previous text is replaced. ``rows`` is a list of dicts
(one table; the first row's keys are the header), or ``{heading: rows}`` for
several tables on one page. Values are written as they are: format the
numbers before (``f"{t:.3f}"``), as the printed tables do.
"""

from __future__ import annotations

import os
import shlex
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DOCS_BENCHMARKS = ROOT / "docs" / "benchmarks"


def _cell(value: Any) -> str:
    return " ".join(str(value).split()).replace("|", "\\|") if value is not None else ""


def markdown_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """One markdown table from a list of dicts: the header is the union of their keys, in order met."""
    if not rows:
        return "_(no rows)_\n"
    header = list(dict.fromkeys(k for row in rows for k in row))
    lines = ["| " + " | ".join(_cell(h) for h in header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_cell(row.get(h, "")) for h in header) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def write_markdown(name: str, title: str, rows: Sequence[Mapping[str, Any]] | Mapping[str, Sequence[Mapping[str, Any]]],
                   notes: str | Sequence[str] = "", *, docs_dir: Path | None = None,
                   command: str | None = None) -> Path:
    """Write ``<docs_dir>/<name>.md`` (default ``docs/benchmarks/``) and return its path.

    Set ``CTFLOW_BENCH_NO_DOCS=1`` to leave the pages as they are (a trial run).
    """
    if command is None:
        command = ".venv/bin/python " + " ".join(shlex.quote(a) for a in [os.path.relpath(sys.argv[0], ROOT),
                                                                          *sys.argv[1:]])
    tables = rows if isinstance(rows, Mapping) else {"": rows}
    parts = [f"# {title}", "", f"Written by `{command}`.", ""]
    for heading, table in tables.items():
        if heading:
            parts += [f"## {heading}", ""]
        parts += [markdown_table(table)]
    if isinstance(notes, str):
        notes = [notes] if notes else []
    parts += [n.rstrip() + "\n" for n in notes]
    out = Path(docs_dir) if docs_dir is not None else DOCS_BENCHMARKS
    path = out / f"{name}.md"
    if os.environ.get("CTFLOW_BENCH_NO_DOCS"):
        return path
    out.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(parts))
    print(f"wrote {path}")
    return path


def parse_output(text: str) -> tuple[dict[str, list[dict[str, str]]], list[str]]:
    """Split a benchmark's printed output into its markdown tables and the rest.

    Returns ``({heading: rows}, other_lines)``: a table's heading is the last
    ``#`` line printed before it (numbered when two tables share one); every
    line that is neither a table nor a heading is kept, in order, in ``other_lines``.
    """
    tables: dict[str, list[dict[str, str]]] = {}
    other: list[str] = []
    heading, header, rows = "", None, None
    lines = text.splitlines() + [""]
    for line in lines:
        s = line.strip()
        if s.startswith("|") and s.endswith("|"):
            cells = [c.strip() for c in s.strip("|").split("|")]
            if header is None:
                header, rows = cells, []
            elif not all(set(c) <= set("-: ") for c in cells):
                rows.append(dict(zip(header, cells, strict=False)))
            continue
        if header is not None:  # a table just ended
            name, i = heading or "results", 2
            while name in tables:
                name, i = f"{heading or 'results'} ({i})", i + 1
            tables[name] = rows
            header, rows = None, None
        if s.startswith("#"):
            heading = s.lstrip("#").strip()
        elif s:
            other.append(line.rstrip())
    return tables, other


class _Tee:
    def __init__(self, stream):
        self.stream, self.parts = stream, []

    def write(self, s):
        self.parts.append(s)
        return self.stream.write(s)

    def flush(self):
        self.stream.flush()

    def __getattr__(self, name):
        return getattr(self.stream, name)


class recording:
    """``with recording(name, title): main()``: print as before, then write the page from what was printed.

    The printed markdown tables become the page's tables (:func:`parse_output`);
    the other lines follow them as a text block. Nothing is written when the
    benchmark raises.
    """

    def __init__(self, name: str, title: str, notes: str = ""):
        self.name, self.title, self.notes = name, title, notes

    def __enter__(self):
        self._tee = _Tee(sys.stdout)
        sys.stdout = self._tee
        return self

    def __exit__(self, kind, value, tb):
        sys.stdout = self._tee.stream
        if kind is not None:
            return False
        tables, other = parse_output("".join(self._tee.parts))
        notes = [self.notes] if self.notes else []
        if other:
            notes.append("Printed beside the tables:\n\n```text\n" + "\n".join(other) + "\n```")
        write_markdown(self.name, self.title, tables, notes)
        return False
