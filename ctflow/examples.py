"""``ctflow init DIR``: the example workflows and the sample data, written where a user works.

The workflows (``ctflow.workflows``) and the samples (``ctflow.data``) are
package data, so this works from a wheel as from a clone. The workflows refer
to the samples as ``../data/...`` (beside the repository's ``workflows/``);
in DIR the samples sit in ``DIR/data/``, and the paths are written so.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from .errors import WorkflowError

#: the folders of ``ctflow.data`` that the workflows read: simulated samples, and measured scans and a volume
SAMPLE_FOLDERS = ("sample", "real")
#: what the samples' paths read in the shipped workflows, and in DIR
SOURCE_PREFIX, INIT_PREFIX = '"../data/', '"data/'


def _files(root, below: str = "") -> list[tuple[str, object]]:
    """(relative path, resource) of every file under ``root`` (a Traversable), sorted."""
    out = []
    for entry in root.iterdir():
        name = f"{below}{entry.name}"
        if entry.is_dir():
            if not entry.name.startswith((".", "__")):
                out += _files(entry, name + "/")
        elif not entry.name.startswith(".") and not entry.name.endswith((".py", ".pyc")):
            out.append((name, entry))
    return sorted(out, key=lambda item: item[0])


def plan() -> list[tuple[str, object]]:
    """(path relative to DIR, resource) of what :func:`init` writes: the workflows, then ``data/sample/`` and
    ``data/real/``."""
    flows = [(name, r) for name, r in _files(resources.files("ctflow.workflows")) if name.endswith(".toml")]
    data = resources.files("ctflow.data")
    samples = [(f"data/{folder}/{name}", r) for folder in SAMPLE_FOLDERS for name, r in _files(data / folder)]
    return flows + samples


def init(dest: Path, *, force: bool = False) -> list[Path]:
    """Write the example workflows and the sample data into ``dest``; return the files written.

    Raises :class:`WorkflowError` (one line) when a file would be overwritten without ``force``,
    or when ``dest`` is a file.
    """
    dest = Path(dest)
    if dest.exists() and not dest.is_dir():
        raise WorkflowError(f"init {dest}: is a file; give a folder (new or empty)")
    items = plan()
    if not force:
        taken = [name for name, _ in items if (dest / name).exists()]
        if taken:
            raise WorkflowError(f"init {dest}: {taken[0]} exists ({len(taken)} of the {len(items)} files); "
                                "pass --force to overwrite them, or give another folder")
    written = []
    for name, resource in items:
        target = dest / name
        target.parent.mkdir(parents=True, exist_ok=True)
        if name.endswith(".toml"):
            target.write_text(resource.read_text(encoding="utf-8").replace(SOURCE_PREFIX, INIT_PREFIX),
                              encoding="utf-8")
        else:
            target.write_bytes(resource.read_bytes())
        written.append(target)
    return written
