"""Toy tasks for the engine's tests: they know nothing of CT.

``make``   writes a ramp volume ``value * arange`` of a given shape;
``scale``  multiplies a volume chunk-parallel;
``total``  sums a volume into a table;
``sleepy`` waits (for kill and concurrency tests) and passes its input on;
``boom``   fails on purpose;
``npyvolume``, ``npylabels`` write a .npy file as a zarr volume or labels (fixtures for
the stages downstream of reconstruction).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import dask.array as da
import numpy as np
from pydantic import Field

from ctflow import Params, StageContext, Task

from .helpers import offset


class MakeParams(Params):
    shape: tuple[int, int, int] = (8, 8, 8)
    value: float = Field(1.0, description="the ramp's slope")
    seed: int = 0


def make(ctx: StageContext):
    n = int(np.prod(ctx.params.shape))
    data = da.arange(n, dtype="float32", chunks=max(1, n // 4)).reshape(ctx.params.shape) * ctx.params.value
    ctx.write_array("volume", data + offset(), main=True,
                    image={"axes": ("z", "y", "x"), "scale": (1.0, 1.0, 1.0)})
    return {"voxels": n}


class ScaleParams(Params):
    factor: float = Field(2.0, gt=0, le=10, description="a factor")
    mode: str = "plain"


def scale(ctx: StageContext):
    vol = ctx.input().array()
    ctx.write_array("volume", vol * ctx.params.factor, main=True)
    loud = ctx.params.factor > 4
    return {"applied": ctx.params.factor, **({"warnings": [f"factor {ctx.params.factor:g} is above 4"]} if loud else {})}


def scale_preview(inputs, params, out: Path) -> list[Path]:
    """The first slice of the input, scaled, as .npy: what the stage would write there."""
    from ctflow.artifacts import main_array_name, open_zarr

    group = open_zarr(Path(inputs["input"]))
    np.save(out, np.asarray(group[main_array_name(group)][0]) * params.factor)
    return [out]


class TotalParams(Params):
    pass


def total(ctx: StageContext):
    vol = ctx.input().array()
    (s,) = ctx.compute([vol.sum()])
    ctx.write_table({"rows": [{"sum": float(s)}]})
    return {"sum": float(s)}


class SleepyParams(Params):
    seconds: float = 1.0
    marker: str = ""


def sleepy(ctx: StageContext):
    if ctx.params.marker:
        Path(ctx.params.marker).write_text(str(os.getpid()))
    # a "<marker>.fast" file cuts the wait short without changing the key
    t0 = time.monotonic()
    while time.monotonic() - t0 < ctx.params.seconds:
        if ctx.params.marker and Path(ctx.params.marker + ".fast").exists():
            break
        time.sleep(0.05)
    vol = ctx.input().array()
    ctx.write_array("volume", vol, main=True)
    counter = Path(str(ctx.params.marker) + ".count") if ctx.params.marker else None
    if counter is not None:
        with open(counter, "a") as f:
            f.write("x")
    return {}


class BoomParams(Params):
    message: str = "boom"


def boom(ctx: StageContext):
    raise RuntimeError(ctx.params.message)


class JoinParams(Params):
    pass


def join(ctx: StageContext):
    a = ctx.input("a").array()
    b = ctx.input("b").array()
    ctx.write_array("volume", a + b, main=True)


make_task = Task(name="make", version="1", params=MakeParams, output="zarr/volume", run=make)
scale_task = Task(name="scale", version="1", params=ScaleParams, inputs={"input": "zarr/volume"},
                  output="zarr/volume", run=scale, libraries=("numpy",), previews={"slice": scale_preview})
total_task = Task(name="total", version="1", params=TotalParams, inputs={"input": "zarr"},
                  output="table", run=total)
sleepy_task = Task(name="sleepy", version="1", params=SleepyParams, inputs={"input": "zarr/volume"},
                   output="zarr/volume", run=sleepy)
boom_task = Task(name="boom", version="1", params=BoomParams, inputs={"input": "zarr"},
                 output="zarr/volume", run=boom)
join_task = Task(name="join", version="1", params=JoinParams,
                 inputs={"a": "zarr/volume", "b": "zarr/volume"}, output="zarr/volume", run=join)


class NpyParams(Params):
    path: str
    spacing: float = 1.0
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)


def _npy(ctx: StageContext, name: str):
    data = np.load(Path(ctx.params.path) if Path(ctx.params.path).is_absolute()
                   else ctx.workflow_dir / ctx.params.path, mmap_mode="r")
    s = ctx.params.spacing
    ctx.write_array(name, da.from_array(data, chunks=ctx.default_chunks(data.shape)), main=True,
                    image={"axes": ("z", "y", "x"), "scale": (s, s, s), "translation": ctx.params.origin})
    ctx.group().attrs["spacing_mm"] = [s, s, s]
    ctx.group().attrs["origin_mm"] = list(ctx.params.origin)


def npy_volume(ctx: StageContext):
    _npy(ctx, "volume")


def npy_labels(ctx: StageContext):
    _npy(ctx, "labels")


def _npy_fingerprint(params, workflow_dir):
    p = Path(params.path) if Path(params.path).is_absolute() else Path(workflow_dir) / params.path
    st = p.stat()
    return {"path": str(p), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


# test fixtures for the stages downstream of a volume: a .npy file as a volume or labels
npyvolume_task = Task(name="npyvolume", version="1", params=NpyParams, output="zarr/volume", run=npy_volume,
                      fingerprint=_npy_fingerprint)
npylabels_task = Task(name="npylabels", version="1", params=NpyParams, output="zarr/labels", run=npy_labels,
                      fingerprint=_npy_fingerprint)


# fixtures for the dashboard and the report: a segmentation with corrections and histograms,
# and a small hexahedral mesh with cell data


class Corrections(Params):
    drop: list[int] = Field(default_factory=list, description="labels to remove")
    merge: list[list[int]] = Field(default_factory=list, description="groups of labels that become one")


class ThresholdParams(Params):
    level: float = 0.5
    corrections: Corrections = Corrections()


def threshold(ctx: StageContext):
    from scipy import ndimage

    vol = np.asarray(ctx.input().array())
    labels, n = ndimage.label(vol > ctx.params.level)
    lut = np.arange(n + 1)
    for group in ctx.params.corrections.merge:
        for g in group:
            lut[lut == lut[g]] = min(group)
    for g in ctx.params.corrections.drop:
        lut[lut == lut[g]] = 0
    labels = lut[labels].astype(np.uint32)
    ctx.write_array("labels", labels, main=True, image={"axes": ("z", "y", "x"), "scale": (1.0, 1.0, 1.0)})
    edges = np.linspace(float(vol.min()), float(vol.max()) + 1e-6, 17)
    ctx.write_array("histograms/edges", edges)
    ctx.write_array("histograms/before", np.histogram(vol, edges)[0])
    ctx.write_array("histograms/after", np.histogram(vol[labels > 0], edges)[0])
    return {"objects": int(len(np.unique(labels)) - 1)}


class VoxelHexParams(Params):
    pass


def voxel_hex(ctx: StageContext):
    import meshio

    labels = np.asarray(ctx.input().array())
    zyx = np.argwhere(labels > 0)
    corners = np.array([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)])
    xyz = zyx[:, ::-1]
    pts = (xyz[:, None, :] + corners[None]).reshape(-1, 3).astype(float)
    uniq, inv = np.unique(pts, axis=0, return_inverse=True)
    cells = inv.reshape(-1, 8)
    sj = np.linspace(0.5, 1.0, len(cells))
    von_mises = xyz[:, 2].astype(float) + 0.1 * xyz[:, 0]
    if len(von_mises):  # a stress concentration, as at a clamp: one cell far above the rest
        von_mises[np.argmax(von_mises)] *= 50
    mesh = meshio.Mesh(uniq, [("hexahedron", cells)],
                       cell_data={"scaled_jacobian": [sj], "von_mises": [von_mises],
                                  "label": [labels[tuple(zyx.T)].astype(float)]})
    ctx.write_meshes({"hex": mesh}, {"convention": "points in voxels (x, y, z)"}, ext=".vtu")
    return {"cells": int(len(cells)), "min_scaled_jacobian": float(sj.min()) if len(sj) else 0.0}


threshold_task = Task(name="threshold", version="1", params=ThresholdParams, inputs={"input": "zarr/volume"},
                      output="zarr/labels", run=threshold, headline=("objects",),
                      edits={"corrections.drop": "labels", "corrections.merge": "label-groups"})
voxelhex_task = Task(name="voxelhex", version="1", params=VoxelHexParams, inputs={"input": "zarr/labels"},
                     output="mesh/hex", run=voxel_hex, uses_chunks=False,
                     quality_fields=("scaled_jacobian",), stress_fields=("von_mises",),
                     headline=("cells", "min_scaled_jacobian"))
