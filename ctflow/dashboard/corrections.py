"""Label corrections from the dashboard, written into the workflow file.

A task declares what the page may edit (:attr:`ctflow.Task.edits`); the page's
buttons take a role per kind of edit (:data:`ROLES`). :func:`write_corrections`
rewrites the stage's table with tomlkit, keeping the file's comments and
formatting, and refuses a file that changed on disk since the page read it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ..config import RESERVED_STAGE_KEYS, explain_validation, load_workflow
from ..errors import CorrectionError


def file_version(data: bytes) -> str:
    """The version the page holds of a workflow file: a digest of its bytes."""
    return hashlib.sha256(data).hexdigest()[:16]


#: what the page does with each kind of ``Task.edits``: its buttons' roles
ROLES = {"labels": "drop", "label-groups": "merge"}


def editable(spec) -> dict[str, str]:
    """``{role: dotted parameter key}`` that the stage's task lets the dashboard edit (``Task.edits``)."""
    return {ROLES[kind]: key for key, kind in spec.task.edits.items() if kind in ROLES}


def dotted(data: Mapping[str, Any], key: str) -> Any:
    for part in key.split("."):
        if not isinstance(data, Mapping) or part not in data:
            return None
        data = data[part]
    return data


def _labels_list(value: Any, where: str) -> list[int]:
    if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise CorrectionError(f"{where} = {json.dumps(value)}: must be a list of label numbers, such as [2, 5]")
    if any(v < 0 for v in value):
        raise CorrectionError(f"{where} = {json.dumps(value)}: label numbers are >= 0")
    return [int(v) for v in value]


def write_corrections(path: Path, stage: str, drop: Any, merge: Any, *, version: str | None = None) -> str:
    """Write ``drop`` and ``merge`` into the keys that the stage's task lets the dashboard edit.

    The keys are the task's ``Task.edits``; the file's formatting is kept.
    Other keys of the table are kept. ``version`` is the file's version that the
    page saw: a file changed since is not overwritten. Returns the new version.
    """
    import tomlkit

    text = path.read_bytes()
    if version is not None and file_version(text) != version:
        raise CorrectionError(f"{path.name}: the workflow file changed on disk since the page loaded it; "
                              "the page has reloaded it: check the corrections and save again")
    config = load_workflow(path)
    if stage not in config.stages:
        raise CorrectionError(f"{path.name}: no stage {stage!r}; stages are: {', '.join(config.order)}")
    spec = config.stages[stage]
    keys = editable(spec)
    if not keys:
        raise CorrectionError(f"{path.name}: stage {stage!r} (task {spec.task.name!r}) takes no corrections")
    where = f"stages.{stage}"
    drop = _labels_list(drop, f"{where}.{keys.get('drop', 'drop')}")
    merge_at = f"{where}.{keys.get('merge', 'merge')}"
    if not isinstance(merge, list):
        raise CorrectionError(f"{merge_at} = {json.dumps(merge)}: must be a list of label groups, such as [[3, 4]]")
    groups = []
    for i, g in enumerate(merge):
        g = _labels_list(g, f"{merge_at}[{i}]")
        if len(set(g)) < 2:
            raise CorrectionError(f"{merge_at}[{i}] = {json.dumps(g)}: a merge names two or more different labels")
        groups.append(g)
    for lab in drop:
        if any(lab in g for g in groups):
            raise CorrectionError(f"{where}: label {lab} is both dropped and merged; choose one")
    doc = tomlkit.parse(text.decode("utf-8"))
    for role, value in (("drop", drop), ("merge", groups)):
        if role not in keys:
            if value:
                raise CorrectionError(f"{where}: task {spec.task.name!r} takes no labels to {role}")
            continue
        *parents, leaf = keys[role].split(".")
        table = doc["stages"][stage]
        for part in parents:
            if part not in table:
                if not value:
                    break
                table[part] = tomlkit.table()
            table = table[part]
        else:
            if value or leaf in table:
                table[leaf] = value
    params_raw = {k: v for k, v in doc.unwrap()["stages"][stage].items() if k not in RESERVED_STAGE_KEYS}
    from pydantic import ValidationError

    try:
        spec.task.params.model_validate(params_raw)
    except ValidationError as e:
        err = e.errors()[0]
        loc = ".".join(str(p) for p in err["loc"])
        raise CorrectionError(f"{path.name}: stages.{stage}.{loc}: {explain_validation(err, spec.task.params)}") from e
    new = tomlkit.dumps(doc).encode("utf-8")
    tmp = path.with_name(f".{path.name}.dashboard.tmp")
    tmp.write_bytes(new)
    with contextlib.suppress(OSError):
        os.chmod(tmp, path.stat().st_mode & 0o7777)
    os.replace(tmp, path)
    return file_version(new)


