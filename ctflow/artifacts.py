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


def fit_chunks(chunks: tuple[int, ...], shape: tuple[int, ...]) -> tuple[int, ...]:
    """The workflow's chunk shape fitted to an array of ``shape`` (trailing axes match).

    >>> fit_chunks((32, 256, 256), (10, 100))
    (10, 100)
    """
    base = list(chunks)[-len(shape):] if len(shape) <= len(chunks) else (
        list(shape[: len(shape) - len(chunks)]) + list(chunks))
    return tuple(max(1, min(int(c), int(s))) for c, s in zip(base, shape, strict=True))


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


def image_geometry(group, name: str) -> dict[str, Any]:
    """``{"axes", "scale", "translation", "unit"}`` of array ``name`` from its group's NGFF ``multiscales``.

    Arrays without an NGFF entry get unit scale, zero translation and no unit.
    """
    leaf = name.rpartition("/")[2]
    parent = group[name.rpartition("/")[0]] if "/" in name else group
    ndim = parent[leaf].ndim
    for ms in dict(parent.attrs).get("ome", {}).get("multiscales", []):
        for ds in ms.get("datasets", []):
            if ds.get("path") == leaf:
                geo = {"axes": [a["name"] for a in ms["axes"]], "scale": [1.0] * ndim,
                       "translation": [0.0] * ndim, "unit": next((a.get("unit") for a in ms["axes"] if "unit" in a), None)}
                for t in ds.get("coordinateTransformations", []):
                    if t["type"] in ("scale", "translation"):
                        geo[t["type"]] = [float(v) for v in t[t["type"]]]
                return geo
    return {"axes": list("zyx"[-ndim:]) if ndim <= 3 else [f"d{i}" for i in range(ndim)],
            "scale": [1.0] * ndim, "translation": [0.0] * ndim, "unit": None}


def _slabs(arr):
    """Boxes of whole rows of chunks along the first axis: what an export holds in memory at once."""
    step = arr.chunks[0] if arr.ndim else 1
    if arr.ndim == 0:
        yield ()
        return
    for start in range(0, arr.shape[0], step):
        yield (slice(start, min(start + step, arr.shape[0])),)


def _volume(arr, ext: str, out: Path) -> None:
    if arr.ndim != 3:
        raise ArtifactError(f"{out}: {ext} holds a 3D volume; this array has shape {list(arr.shape)}; "
                            "use .npy or .zarr")


def _itk_image(arr, geo: dict[str, Any]):
    """A SimpleITK image of the 3D ``arr`` (z, y, x), spacing and origin in mm (x, y, z), filled slab by slab.

    SimpleITK writes NRRD and MetaImage from a whole image in memory; there is no slab-wise write.
    So the image is allocated once and each slab pasted into it in place (``image[..] = slab`` is
    SimpleITK's in-place paste): the export holds one copy of the volume and one slab, never two copies.
    """
    import numpy as np
    import SimpleITK as sitk

    factor = _to_mm(geo["unit"])
    first = sitk.GetImageFromArray(np.ascontiguousarray(arr[0:1]))
    image = sitk.Image([int(arr.shape[2]), int(arr.shape[1]), int(arr.shape[0])], first.GetPixelID())
    for box in _slabs(arr):
        z = box[0]
        image[:, :, z.start:z.stop] = sitk.GetImageFromArray(np.ascontiguousarray(arr[box]))
    image.SetSpacing([float(v) * factor for v in geo["scale"][::-1]])
    image.SetOrigin([float(v) * factor for v in geo["translation"][::-1]])
    return image


def _write_itk(out: Path, arr, geo: dict[str, Any], ext: str) -> None:
    import SimpleITK as sitk

    _volume(arr, ext, out)
    sitk.WriteImage(_itk_image(arr, geo), str(out), useCompression=False)


def _write_nrrd(out: Path, arr, geo: dict[str, Any]) -> None:
    """NRRD through SimpleITK (ITK's NRRD writer), spacing and origin in mm; see :func:`_itk_image`."""
    _write_itk(out, arr, geo, ".nrrd")


def _write_mha(out: Path, arr, geo: dict[str, Any]) -> None:
    """MetaImage with its data in the same file (``.mha``) through SimpleITK, spacing and origin in mm."""
    _write_itk(out, arr, geo, ".mha")


def _write_ome_tiff(out: Path, arr, geo: dict[str, Any]) -> None:
    """OME-TIFF, one page per slice, written slice by slice, with PhysicalSize{X,Y,Z} and their unit."""
    import tifffile

    if arr.ndim != 3:
        tifffile.imwrite(out, arr[...], ome=True, photometric="minisblack")
        return
    (dz, dy, dx), unit = geo["scale"], _short_unit(geo["unit"]) or "pixel"
    metadata = {"axes": "ZYX", "PhysicalSizeX": dx, "PhysicalSizeY": dy, "PhysicalSizeZ": dz,
                "PhysicalSizeXUnit": unit, "PhysicalSizeYUnit": unit, "PhysicalSizeZUnit": unit}

    def pages():
        for box in _slabs(arr):
            yield from arr[box]

    tifffile.imwrite(out, pages(), shape=arr.shape, dtype=arr.dtype, ome=True, metadata=metadata,
                     photometric="minisblack")


#: NGFF's unit names and their short forms (OME-TIFF, NRRD) and factor to millimetres (MetaImage)
UNITS = {"millimeter": ("mm", 1.0), "micrometer": ("µm", 1e-3), "nanometer": ("nm", 1e-6),
         "centimeter": ("cm", 10.0), "meter": ("m", 1e3)}


def _short_unit(unit: str | None) -> str | None:
    return UNITS.get(unit, (unit, 1.0))[0] if unit else None


def _to_mm(unit: str | None) -> float:
    return UNITS.get(unit, (unit, 1.0))[1] if unit else 1.0

EXPORTS = {
    "zarr": (".zarr", ".npy", ".tif", ".tiff", ".nrrd", ".mha", ".raw"),
    "mesh": (".ply", ".stl", ".obj", ".vtk", ".vtu", ".off", ".inp", ".msh", ".xdmf"),
    "table": (".json", ".csv"),
}


#: mesh formats that hold node and element sets as such (meshio writes them there)
SET_FORMATS = (".inp", ".msh", ".med")
#: mesh formats that hold named data arrays (VTK's, XDMF): sets become arrays there
ARRAY_FORMATS = (".vtu", ".vtk", ".xdmf")


def sets_as_arrays(mesh, *, keep: bool = True):
    """A copy of ``mesh`` for formats without sets: each node set as a 0/1 point array ``set_<name>``, each
    element set as a 0/1 cell array ``set_<name>`` unless an integer cell array already says it (such as
    ``label == 2`` for the set ``label-2``); with ``keep=False`` (PLY, STL, ...) the sets are left out.

    meshio would otherwise fold all node sets into one array named after all of them joined.
    """
    import meshio
    import numpy as np

    point_data = dict(mesh.point_data)
    cell_data = {k: list(v) for k, v in mesh.cell_data.items()}
    if keep:
        for name, idx in (mesh.point_sets or {}).items():
            flag = np.zeros(len(mesh.points), np.uint8)
            flag[np.asarray(idx, dtype=np.int64)] = 1
            point_data[f"set_{name}"] = flag
        for name, blocks in (mesh.cell_sets or {}).items():
            flags = []
            for block, idx in zip(mesh.cells, blocks, strict=False):
                flag = np.zeros(len(block.data), np.uint8)
                flag[np.asarray(idx if idx is not None else [], dtype=np.int64)] = 1
                flags.append(flag)
            if not _said_by(flags, cell_data):
                cell_data[f"set_{name}"] = flags
    return meshio.Mesh(mesh.points, mesh.cells, point_data=point_data, cell_data=cell_data,
                       field_data=dict(mesh.field_data))


def _said_by(flags, cell_data) -> bool:
    """Whether some integer-valued cell array equals one value exactly on the cells flagged."""
    import numpy as np

    for arrays in cell_data.values():
        if len(arrays) != len(flags):
            continue
        values = [np.asarray(a) for a in arrays]
        if any(v.ndim != 1 or not np.all(np.mod(v, 1) == 0) for v in values):
            continue
        inside = np.concatenate([v[f == 1] for v, f in zip(values, flags, strict=True)])
        if len(inside) and np.all(inside == inside[0]) and all(
                np.array_equal(v == inside[0], f == 1) for v, f in zip(values, flags, strict=True)):
            return True
    return False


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
        name = main_array_name(group)
        arr = group[name]
        if ext == ".npy":
            out_arr = np.lib.format.open_memmap(out, mode="w+", dtype=arr.dtype, shape=arr.shape)
            for box in _slabs(arr):
                out_arr[box] = arr[box]
            out_arr.flush()
            del out_arr
        elif ext == ".raw":
            with open(out, "wb") as f:
                for box in _slabs(arr):
                    np.ascontiguousarray(arr[box]).tofile(f)
        else:
            geometry = image_geometry(group, name)
            {".nrrd": _write_nrrd, ".mha": _write_mha}.get(ext, _write_ome_tiff)(out, arr, geometry)
        return [out]
    if storage == "mesh":
        import meshio

        meshes = open_meshes(entry)
        written = []
        for name, mesh in meshes.items():
            target = out if len(meshes) == 1 else out.with_name(f"{out.stem}_{name}{ext}")
            meshio.write(target, mesh if ext in SET_FORMATS else sets_as_arrays(mesh, keep=ext in ARRAY_FORMATS))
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


# ---------------------------------------------------------------- OME-Zarr with pyramids

#: a pyramid halves its levels while the longest axis exceeds this and the next level's shortest stays
#: at least :data:`PYRAMID_MIN`
PYRAMID_ABOVE, PYRAMID_MIN = 32, 16


def pyramid_shapes(shape: Sequence[int]) -> list[tuple[int, ...]]:
    """The levels' shapes of a 3D volume: each half the last (rounded down)."""
    levels = [tuple(int(s) for s in shape)]
    while max(levels[-1]) > PYRAMID_ABOVE and min(s // 2 for s in levels[-1]) >= PYRAMID_MIN:
        levels.append(tuple(s // 2 for s in levels[-1]))
    return levels


def _mode_2x2x2(block):
    """The most frequent of each 2x2x2 cell's eight labels (ties: the smallest); never an average."""
    import numpy as np

    z, y, x = (s // 2 for s in block.shape)
    cells = block[: 2 * z, : 2 * y, : 2 * x].reshape(z, 2, y, 2, x, 2).transpose(0, 2, 4, 1, 3, 5).reshape(z, y, x, 8)
    cells = np.sort(cells, axis=-1)
    counts = (cells[..., :, None] == cells[..., None, :]).sum(-1)
    return np.take_along_axis(cells, counts.argmax(-1)[..., None], -1)[..., 0]


def _levels(arr, *, labels: bool):
    """Dask arrays of the pyramid: 2x2x2 means of an image, 2x2x2 modes of labels, chunk by chunk."""
    import dask.array as da
    import numpy as np

    level = da.from_zarr(arr)
    out = [level]
    for shape in pyramid_shapes(arr.shape)[1:]:
        prev = out[-1][tuple(slice(0, 2 * s) for s in shape)]
        prev = prev.rechunk(tuple(max(2, c - c % 2) for c in (ch[0] for ch in prev.chunks)))
        if labels:
            nxt = prev.map_blocks(_mode_2x2x2, dtype=prev.dtype,
                                  chunks=tuple(tuple(c // 2 for c in ch) for ch in prev.chunks))
        else:
            nxt = da.coarsen(np.mean, prev, {0: 2, 1: 2, 2: 2}).astype(prev.dtype)
        out.append(nxt)
    return out


def _palette(n: int) -> list[dict[str, Any]]:
    """Distinct colours for labels 1..n (golden-ratio hues), 0 transparent."""
    import colorsys

    colours = [{"label-value": 0, "rgba": [0, 0, 0, 0]}]
    for v in range(1, n + 1):
        r, g, b = colorsys.hsv_to_rgb((v * 0.618033988749895) % 1.0, 0.65, 0.95)
        colours.append({"label-value": v, "rgba": [int(255 * r), int(255 * g), int(255 * b), 255]})
    return colours


def _write_multiscale(group, arr, geo: dict[str, Any], *, name: str, labels: bool) -> dict[str, Any]:
    """The pyramid of ``arr`` as arrays ``0``, ``1``, ... of ``group``; its ``multiscales`` entry."""
    import dask.array as da

    levels = _levels(arr, labels=labels)
    datasets = []
    for i, level in enumerate(levels):
        factor = 2 ** i
        scale = [s * factor for s in geo["scale"]]
        translation = [t + (s * factor - s) / 2 for t, s in zip(geo["translation"], geo["scale"], strict=True)]
        target = group.create_array(str(i), shape=level.shape, dtype=level.dtype, fill_value=0,
                                    chunks=tuple(min(64, s) for s in level.shape),
                                    dimension_names=tuple(geo["axes"]))
        da.to_zarr(level.rechunk(target.chunks), target, compute=True)
        datasets.append({"path": str(i), "coordinateTransformations": [
            {"type": "scale", "scale": scale}, {"type": "translation", "translation": translation}]})
    entry = ngff_multiscale("0", axes=geo["axes"], scale=geo["scale"], unit=geo["unit"] or "millimeter",
                            name=name)
    entry["datasets"] = datasets
    return entry


def write_ngff(out: Path, image, geo: dict[str, Any], *, name: str, labels: Mapping[str, Any] | None = None) -> Path:
    """An OME-Zarr (NGFF 0.5, zarr v3) of a 3D ``image`` (a zarr array) with its pyramid, and
    ``labels`` (``{name: zarr array}`` of the same shape) as its ``labels/`` with colours.

    Levels are computed chunk by chunk (dask); each group holds one multiscale; the arrays carry
    ``dimension_names``. napari opens the result with napari-ome-zarr.
    """
    import dask.array as da
    import zarr

    if image.ndim != 3 or len(geo["axes"]) != 3:
        raise ArtifactError(f"{out}: .ome.zarr holds a 3D volume; this array has shape {list(image.shape)}; "
                            "use .zarr")
    if out.exists():
        raise ArtifactError(f"{out}: already exists; choose a new path")
    root = zarr.open_group(str(out), mode="w", zarr_format=3)
    entry = _write_multiscale(root, image, geo, name=name, labels=False)
    root.attrs["ome"] = {"version": "0.5", "multiscales": [entry]}
    if labels:
        holder = root.create_group("labels")
        holder.attrs["ome"] = {"version": "0.5", "labels": list(labels)}
        for label_name, arr in labels.items():
            if tuple(arr.shape) != tuple(image.shape):
                raise ArtifactError(f"{out}: labels {label_name!r} of shape {list(arr.shape)} do not match the "
                                    f"image's {list(image.shape)}")
            g = holder.create_group(label_name)
            lentry = _write_multiscale(g, arr, geo, name=label_name, labels=True)
            n = int(da.from_zarr(arr).max().compute())
            g.attrs["ome"] = {"version": "0.5", "multiscales": [lentry],
                              "image-label": {"version": "0.5", "colors": _palette(n), "source": {"image": "../../"}}}
    return out
