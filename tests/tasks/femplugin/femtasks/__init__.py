"""Test-only tasks feeding the fem stage: ``femmesh`` writes a test hex mesh (mesh/hex),
``femvolume`` a grey-value volume (zarr/volume) with a gradient along z for density mapping."""

from __future__ import annotations

from typing import Literal

import numpy as np

from ctflow import Params, StageContext, Task

from .meshes import box_mask, cylinder_mask, floating_mask, voxel_hexmesh


class FemMeshParams(Params):
    shape: Literal["box", "cylinder", "cantilever", "floating"] = "box"
    size: tuple[int, int, int] = (4, 4, 8)  # box: voxels along x, y, z
    radius: float = 4.0
    length: int = 10
    spacing: float = 1.0


def femmesh(ctx: StageContext):
    p = ctx.params
    if p.shape == "box":
        mesh = voxel_hexmesh(box_mask(*p.size), spacing=p.spacing)
    elif p.shape == "cylinder":
        mesh = voxel_hexmesh(cylinder_mask(p.radius, p.length), spacing=p.spacing)
    elif p.shape == "cantilever":
        mesh = voxel_hexmesh(box_mask(2, 2, p.length), spacing=p.spacing)
    else:
        mask, labels = floating_mask()
        mesh = voxel_hexmesh(mask, spacing=p.spacing, labels=labels)
    ctx.write_meshes({"hex": mesh}, {"elements": len(mesh.cells[0].data)}, ext=".vtu")
    return {"elements": len(mesh.cells[0].data)}


class FemVolumeParams(Params):
    shape: tuple[int, int, int] = (8, 4, 4)  # (Z, Y, X)
    low: float = 0.0
    high: float = 1.0
    spacing: float = 1.0


def femvolume(ctx: StageContext):
    p = ctx.params
    z = np.linspace(p.low, p.high, p.shape[0], dtype=np.float32)
    data = np.broadcast_to(z[:, None, None], p.shape).copy()
    s = p.spacing
    ctx.write_array("volume", data, main=True, image={"axes": ("z", "y", "x"), "scale": (s, s, s),
                                                    "translation": (s / 2, s / 2, s / 2)})


task = Task(name="femmesh", version="1", params=FemMeshParams, output="mesh/hex", run=femmesh,
            inputs={"volume": "zarr/volume"}, optional_inputs=("volume",))
volume_task = Task(name="femvolume", version="1", params=FemVolumeParams, output="zarr/volume", run=femvolume)
