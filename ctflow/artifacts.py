"""Artifact kinds and how each is written, opened and exported.

Three storage formats, named by the first part of a task's output kind:

``zarr``
    a chunked zarr v3 group at ``<entry>/data.zarr``. Images carry OME-Zarr
    (NGFF 0.5) ``multiscales`` metadata (axes, units, scale and translation), so
    that NGFF readers (napari, ome-zarr) open them as they are; the group's
    ``ctflow`` attribute names its main array.
``mesh``
    one or more meshes written with meshio at ``<entry>/meshes/<name>.<ext>``,
    with a JSON sidecar ``<entry>/meshes.json``.
``table``
    a JSON document at ``<entry>/table.json`` (and ``table.csv`` when the table
    has rows).
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .errors import ArtifactError
from .paths import copy_tree, local_copy, local_file

ZARR_DIR = "data.zarr"
MESH_DIR = "meshes"
MESH_SIDECAR = "meshes.json"
TABLE_JSON = "table.json"
TABLE_CSV = "table.csv"

STORAGE_FORMATS = ("zarr", "mesh", "table")


def kind_fits(produced: str, accepted: str | tuple[str, ...]) -> bool:
    """Whether an artifact of kind ``produced`` fits a slot that takes ``accepted``.

    Kinds are paths such as ``zarr/volume``; a slot that takes ``zarr`` takes
    every zarr kind, and ``*`` takes anything.

    >>> kind_fits("zarr/volume", "zarr")
    True
    >>> kind_fits("mesh", ("zarr/volume", "zarr/labels"))
    False
    """
    options = (accepted,) if isinstance(accepted, str) else tuple(accepted)
    for option in options:
        if option == "*" or produced == option or produced.startswith(option + "/"):
            return True
    return False


def ngff_multiscale(
    path: str,
    *,
    axes: Sequence[str],
    scale: Sequence[float],
    translation: Sequence[float] | None = None,
    unit: str = "millimeter",
    name: str | None = None,
) -> dict[str, Any]:
    """One NGFF 0.5 ``multiscales`` entry for a single-resolution image.

    ``axes`` are names such as ``("z", "y", "x")``; spatial axes get ``unit``,
    other names (``"angle"``, ``"c"``) get no unit and type ``"channel"`` or
    ``"other"``.
    """
    spatial = {"x", "y", "z"}
    ax = []
    for a in axes:
        if a in spatial:
            ax.append({"name": a, "type": "space", "unit": unit})
        elif a == "t":
            ax.append({"name": a, "type": "time"})
        elif a == "c":
            ax.append({"name": a, "type": "channel"})
        else:
            ax.append({"name": a})
    transforms: list[dict[str, Any]] = [{"type": "scale", "scale": [float(s) for s in scale]}]
    if translation is not None:
        transforms.append({"type": "translation", "translation": [float(t) for t in translation]})
    return {
        "name": name or path,
        "axes": ax,
        "datasets": [{"path": path, "coordinateTransformations": transforms}],
    }


def open_zarr(entry: Path, mode: str = "r"):
    import zarr

    path = entry / ZARR_DIR
    if not path.exists():
        raise ArtifactError(f"{entry}: no {ZARR_DIR} in this entry")
    return zarr.open_group(str(path), mode=mode)


def main_array_name(group) -> str:
    info = dict(group.attrs).get("ctflow", {})
    if "main" in info:
        return info["main"]
    names = sorted(group.array_keys())
    if len(names) == 1:
        return names[0]
    raise ArtifactError(f"{group.store}: the group names no main array; arrays: {', '.join(names)}")


def write_meshes(entry: Path, meshes: Mapping[str, Any], sidecar: Mapping[str, Any], ext: str = ".ply") -> None:
    import meshio

    d = entry / MESH_DIR
    d.mkdir(parents=True, exist_ok=True)
    import numpy as np

    files = {}
    sets = {}
    for name, mesh in meshes.items():
        fn = f"{name}{ext}"
        # most formats drop node and element sets (and meshio's writers fold them
        # into data arrays, in place): keep them beside the mesh instead
        arrays = {f"point_sets/{k}": np.asarray(v) for k, v in (mesh.point_sets or {}).items()}
        for k, blocks in (mesh.cell_sets or {}).items():
            for i, v in enumerate(blocks):
                arrays[f"cell_sets/{k}/{i}"] = np.asarray(v if v is not None else [], dtype=np.int64)
        cells = mesh.cells
        if ext == ".ply":  # PLY has no 64-bit integers
            cells = [meshio.CellBlock(c.type, np.asarray(c.data, dtype=np.int32)) for c in mesh.cells]
        plain = meshio.Mesh(mesh.points, cells, point_data=dict(mesh.point_data),
                            cell_data={k: list(v) for k, v in mesh.cell_data.items()},
                            field_data=dict(mesh.field_data))
        with local_file(d / fn) as target:
            meshio.write(target, plain, binary=True) if ext == ".ply" else meshio.write(target, plain)
        files[name] = f"{MESH_DIR}/{fn}"
        if arrays:
            with local_file(d / f"{name}.sets.npz") as target:
                np.savez_compressed(target, **arrays)
            sets[name] = f"{MESH_DIR}/{name}.sets.npz"
    doc = {"files": files, **({"sets": sets} if sets else {}), **sidecar}
    (entry / MESH_SIDECAR).write_text(json.dumps(doc, indent=1, sort_keys=True))


def open_meshes(entry: Path) -> dict[str, Any]:
    import meshio

    side = entry / MESH_SIDECAR
    if not side.exists():
        raise ArtifactError(f"{entry}: no {MESH_SIDECAR} in this entry")
    import numpy as np

    doc = json.loads(side.read_text())
    out = {}
    for name, rel in doc["files"].items():
        with local_copy(entry / rel) as source:
            mesh = meshio.read(source)
        if name in doc.get("sets", {}):
            with local_copy(entry / doc["sets"][name]) as source, np.load(source) as z:
                cell_sets: dict[str, dict[int, Any]] = {}
                for k in z.files:
                    kind, _, rest = k.partition("/")
                    if kind == "point_sets":
                        mesh.point_sets[rest] = z[k]
                    else:
                        set_name, _, i = rest.rpartition("/")
                        cell_sets.setdefault(set_name, {})[int(i)] = z[k]
                for set_name, blocks in cell_sets.items():
                    mesh.cell_sets[set_name] = [blocks.get(i, np.zeros(0, dtype=np.int64))
                                                for i in range(len(mesh.cells))]
        out[name] = mesh
    return out


def write_table(entry: Path, table: Mapping[str, Any] | Sequence[Mapping[str, Any]]) -> None:
    doc = {"rows": list(table)} if isinstance(table, Sequence) else dict(table)
    (entry / TABLE_JSON).write_text(json.dumps(doc, indent=1, sort_keys=True, default=float))
    rows = doc.get("rows")
    if isinstance(rows, list) and rows and all(isinstance(r, Mapping) for r in rows):
        fields: list[str] = []
        for r in rows:
            fields += [k for k in r if k not in fields]
        f = io.StringIO(newline="")
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: (json.dumps(v) if isinstance(v, (list, dict)) else v) for k, v in r.items()})
        (entry / TABLE_CSV).write_text(f.getvalue())


def open_table(entry: Path) -> dict[str, Any]:
    p = entry / TABLE_JSON
    if not p.exists():
        raise ArtifactError(f"{entry}: no {TABLE_JSON} in this entry")
    return json.loads(p.read_text())


def open_artifact(entry: Path, storage: str):
    """The opened artifact: a zarr group, a meshio.Mesh (or a dict of them), or a dict."""
    if storage == "zarr":
        return open_zarr(entry)
    if storage == "mesh":
        meshes = open_meshes(entry)
        return next(iter(meshes.values())) if len(meshes) == 1 else meshes
    if storage == "table":
        return open_table(entry)
    raise ArtifactError(f"{entry}: unknown storage {storage!r}; known: {', '.join(STORAGE_FORMATS)}")


# ---------------------------------------------------------------- export

EXPORTS = {
    "zarr": (".zarr", ".npy", ".tif", ".tiff", ".raw"),
    "mesh": (".ply", ".stl", ".obj", ".vtk", ".vtu", ".off", ".inp", ".msh", ".xdmf"),
    "table": (".json", ".csv"),
}


def export_artifact(entry: Path, storage: str, out: Path, *, what: str = "the stage") -> list[Path]:
    """Write the artifact in the format that ``out``'s extension names."""
    ext = "".join(out.suffixes[-1:]).lower()
    accepted = EXPORTS.get(storage, ())
    if ext not in accepted:
        raise ArtifactError(
            f"{out}: cannot export {what}'s {storage} artifact as {ext or 'a file without extension'}; "
            f"accepted: {', '.join(accepted)}"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    if storage == "zarr":
        if ext == ".zarr":
            if out.exists():
                raise ArtifactError(f"{out}: already exists; choose a new path")
            copy_tree(entry / ZARR_DIR, out)
            return [out]
        import numpy as np

        group = open_zarr(entry)
        arr = group[main_array_name(group)]
        data = arr[...]
        if ext == ".npy":
            np.save(out, data)
        elif ext == ".raw":
            data.tofile(out)
        else:
            import tifffile

            tifffile.imwrite(out, data)
        return [out]
    if storage == "mesh":
        import meshio

        meshes = open_meshes(entry)
        written = []
        for name, mesh in meshes.items():
            target = out if len(meshes) == 1 else out.with_name(f"{out.stem}_{name}{ext}")
            meshio.write(target, mesh)
            written.append(target)
        return written
    table = open_table(entry)
    if ext == ".json":
        out.write_text(json.dumps(table, indent=1, sort_keys=True))
    else:
        src = entry / TABLE_CSV
        if not src.exists():
            raise ArtifactError(f"{out}: {what}'s table has no rows to write as CSV; use .json")
        out.write_bytes(src.read_bytes())
    return [out]
