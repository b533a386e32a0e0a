"""Draw docs/pipeline.png: one slice, its labels, the hex mesh and the FE field of workflows/quick.toml.

Runs the shipped quick workflow (a 64^3 hand phantom, well under a minute on 2
cores) in a temporary store, so nothing is left in the repository but the
picture::

    .venv/bin/python docs/make_pipeline_figure.py [-o docs/pipeline.png]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

import ctflow  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# the six faces of a VTK-ordered hexahedron, each wound outwards
HEX_FACES = np.array([[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]])


def boundary_faces(cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The quads of a hex mesh that belong to one element only, and that element's index.

    cells : (E, 8) int, VTK node order. Returns (F, 4) node indices and (F,) element indices.
    """
    faces = cells[:, HEX_FACES].reshape(-1, 4)
    owner = np.repeat(np.arange(len(cells)), 6)
    _, inverse, counts = np.unique(np.sort(faces, axis=1), axis=0, return_inverse=True, return_counts=True)
    once = counts[inverse.ravel()] == 1
    return faces[once], owner[once]


def draw_mesh(ax, mesh, values=None, *, cmap="viridis", label=""):
    cells = mesh.cells_dict["hexahedron"]
    faces, owner = boundary_faces(cells)
    polys = mesh.points[faces]
    if values is None:
        coll = Poly3DCollection(polys, facecolor="0.75", edgecolor="0.35", linewidth=0.1)
    else:
        v = np.asarray(values)[owner]
        lo, hi = np.percentile(v, [1, 99])  # the scale of the 1st-99th percentile, as the report draws it
        norm = matplotlib.colors.Normalize(lo, hi)
        coll = Poly3DCollection(polys, facecolor=matplotlib.colormaps[cmap](norm(v)), edgecolor="none")
        sm = matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap)
        plt.colorbar(sm, ax=ax, shrink=0.6, pad=0.02, label=label)
    ax.add_collection3d(coll)
    lo, hi = mesh.points.min(axis=0), mesh.points.max(axis=0)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(hi - lo)
    ax.view_init(elev=20, azim=-60)
    ax.set_axis_off()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--output", type=Path, default=ROOT / "docs" / "pipeline.png")
    parser.add_argument("--workflow", type=Path, default=ROOT / "workflows" / "quick.toml")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        workflow = Path(tmp) / args.workflow.name
        shutil.copy(args.workflow, workflow)  # its store (".ctflow", relative) goes into tmp
        wf = ctflow.Workflow.load(workflow)
        result = wf.run()
        if result.failed:
            errors = "; ".join(f"{n}: {result.stages[n].error}" for n in result.failed)
            raise SystemExit(f"{args.workflow}: stages failed: {errors}")
        volume = np.asarray(wf.artifact("recon")["volume"])
        labels = np.asarray(wf.artifact("seg")["labels"])
        mesh = wf.artifact("mesh")
        fe = wf.artifact("fe")

    z = volume.shape[0] // 2
    fig = plt.figure(figsize=(13, 3.6))
    ax = fig.add_subplot(1, 4, 1)
    ax.imshow(volume[z], cmap="gray")
    ax.set_title(f"reconstruct: slice z = {z} (1/mm)")
    ax.set_axis_off()
    ax = fig.add_subplot(1, 4, 2)
    ax.imshow(volume[z], cmap="gray")
    masked = np.ma.masked_less_equal(labels[z], 1)  # 0 air, 1 the soft-tissue envelope, 2.. the bones
    ax.imshow(masked, cmap="tab10", alpha=0.7, interpolation="nearest")
    ax.set_title("segment: the bones' labels")
    ax.set_axis_off()
    ax = fig.add_subplot(1, 4, 3, projection="3d")
    draw_mesh(ax, mesh)
    ax.set_title(f"hexmesh: {len(mesh.cells_dict['hexahedron'])} hexahedra")
    ax = fig.add_subplot(1, 4, 4, projection="3d")
    draw_mesh(ax, fe, fe.cell_data_dict["von_mises"]["hexahedron"], label="von Mises (MPa)")
    ax.set_title("fem: compression, von Mises")
    fig.suptitle("workflows/quick.toml: a 64³ hand phantom, scan to FE model")
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    args.output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.output, dpi=110)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
