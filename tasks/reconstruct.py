"""The ``reconstruct`` stage: attenuation sinograms to a volume in 1/mm.

Algorithms: ``fbp`` (parallel beam, and fan beam by weighted FBP without
rebinning), ``gridrec`` (a NUFFT Fourier path: parallel beam, and fan beam
by exact rebinning to parallel beam) and ``fdk`` (cone beam). The filter's
``cutoff`` is a fraction of the Nyquist frequency (ASTRA's ``FilterD``
convention; the filter is zero above it), ``order`` the Butterworth window's; see
:mod:`ctflow.tasks.kernels.recon.filters`. ``center`` is a detector column in index
coordinates where ``(n_det - 1) / 2`` is geometric; ``None`` takes the scan's
``center_col`` and ``"auto"`` fits it from the data (parallel beam).

The volume is reconstructed chunk-parallel by blocks of slices; each block
reads only the detector rows it projects onto, so the whole volume is never in
one process. Slice ``z`` (index ``k`` of ``nz``) lies ``(k - (nz-1)/2) * voxel``
above the central detector row ``center_row``; rows map to z with the
magnification of the axis (1 in parallel beam).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from dask import delayed
from pydantic import Field

from ctflow import Params, StageContext, Task

from ._lazy import lazy_module
from .kernels.recon.filters import FILTERS, FilterSpec

da = lazy_module("dask.array")
coverage = lazy_module("ctflow.tasks.kernels.recon.coverage")
fbp = lazy_module("ctflow.tasks.kernels.recon.fbp")
fourier = lazy_module("ctflow.tasks.kernels.recon.gridrec")
halfacq = lazy_module("ctflow.tasks.kernels.recon.halfacq")
axis = lazy_module("ctflow.tasks.kernels.recon.axis")

VERSION = "1"
Algorithm = Literal["fbp", "gridrec", "fdk"]
FilterName = Literal["ramp", "shepp-logan", "cosine", "hamming", "hann", "parzen", "butterworth"]
assert set(FilterName.__args__) == set(FILTERS)


#: bytes of sinogram rows and slices (float32) in one block, at most: 32 slices of a
#: 256² volume from 720 angles, and fewer for larger volumes
BLOCK_BYTES = 34 << 20

class ReconstructParams(Params):
    algorithm: Algorithm = Field("fbp", description="'fbp' (parallel, fan), 'gridrec' (parallel, fan) "
                                                    "or 'fdk' (cone)")
    filter: FilterName = Field("ramp", description="the window applied to the ramp")
    cutoff: float = Field(1.0, gt=0, le=1, description="a fraction of the Nyquist frequency")
    order: int = Field(4, ge=1, le=32, description="the Butterworth filter's order")
    center: float | Literal["auto"] | None = Field(
        None, description="detector column of the rotation axis ((n_det - 1) / 2 is geometric), "
                          "'auto', or none for the scan's own")
    shape: tuple[int, int, int] | None = Field(None, description="volume shape (z, y, x); the scan's by default")
    voxel_mm: float | None = Field(None, gt=0, description="voxel size in mm; the scan's by default")
    slices_per_chunk: int | None = Field(None, ge=1, description="slices per compute block; by default the "
                                         "workflow's z chunk (fewer for large slices); the volume is stored "
                                         "in the workflow's chunks")


def reconstruct_slice(
    sinogram: np.ndarray,
    theta: np.ndarray,
    *,
    algorithm: Literal["fbp", "gridrec"] = "fbp",
    filter: str = "ramp",
    cutoff: float = 1.0,
    order: int = 4,
    center: float | None = None,
) -> np.ndarray:
    """Reconstruct one parallel-beam slice.

    Parameters
    ----------
    sinogram : (n_angles, n_det) ndarray
        Line integrals in detector-pixel units.
    theta : (n_angles,) ndarray
        Projection angles in radians, increasing, covering 180 (or 360) degrees.
    algorithm : {"fbp", "gridrec"}
    filter : str
        ramp | shepp-logan | cosine | hamming | hann | parzen | butterworth.
    cutoff : float
        Fraction of the Nyquist frequency in (0, 1]; the filter is zero above it.
    order : int
        The Butterworth window's order.
    center : float, optional
        Detector column of the rotation axis; ``(n_det - 1) / 2`` by default.

    Returns
    -------
    image : (n_det, n_det) float32 ndarray
        Attenuation per pixel: exact line integrals in pixel units reconstruct
        the attenuation image itself. Pixel ``(i, j)`` sits at
        ``x = j - (n-1)/2``, ``y = i - (n-1)/2``, and the projection at
        ``theta`` integrates along ``(-sin, cos)``.

    Examples
    --------
    >>> theta = np.linspace(0, np.pi, 90, endpoint=False)
    >>> t = np.arange(64) - 31.5
    >>> disc = 2 * np.sqrt(np.clip(20.0**2 - t**2, 0, None)) * 0.5   # mu = 0.5, r = 20
    >>> image = reconstruct_slice(np.tile(disc, (90, 1)), theta)
    >>> round(float(image[24:40, 24:40].mean()), 2)
    0.5
    """
    sino = np.asarray(sinogram, dtype=np.float32)
    if sino.ndim != 2 or sino.shape[0] != np.size(theta):
        raise ValueError(f"sinogram shape {sino.shape} does not match {np.size(theta)} angles "
                         "(expected (n_angles, n_det))")
    spec = FilterSpec(filter, cutoff, order)
    if algorithm == "fbp":
        return fbp.fbp_parallel(sino[:, None, :], theta, filter=spec, center=center)[0]
    if algorithm == "gridrec":
        return fourier.gridrec(sino[:, None, :], theta, filter=spec, center=center)[0]
    raise ValueError(f"unknown algorithm {algorithm!r} for one parallel-beam slice; pick 'fbp' or 'gridrec'")


# ---------------------------------------------------------------- chunk blocks

def _slice_rows(z_mm: np.ndarray, *, row_pitch: float, magnification: float, center_row: float):
    """Fractional detector row of each slice (parallel and fan beam)."""
    return z_mm * magnification / row_pitch + center_row


def _interpolate_rows(sub: np.ndarray, rows: np.ndarray, row0: int) -> np.ndarray:
    """(K, n_slices, n_det) sinograms at fractional ``rows``; exact rows are copied as they are."""
    n_avail = sub.shape[1]
    out = np.empty((sub.shape[0], rows.size, sub.shape[2]), dtype=np.float32)
    for s, r in enumerate(rows):
        i = int(np.floor(r)) - row0
        f = float(r - np.floor(r))
        if f == 0.0 or i + 1 >= n_avail:
            out[:, s] = sub[:, min(max(i, 0), n_avail - 1)]
        else:
            out[:, s] = (1 - f) * sub[:, i] + f * sub[:, i + 1]
    return out


def _half_weighted(sino: np.ndarray, theta: np.ndarray, geo: dict) -> np.ndarray:
    """A half acquisition's views weighted so that each line's two measurements sum to one, and padded."""
    if not geo["half"]:
        return sino
    out, _ = halfacq.weight_displaced_detector(sino, theta, center=geo["half"]["center"], r_src=geo["r_src"],
                                               r_det=geo["r_det"])
    return out


def _recon_block(sub, theta, rows, row0, geo, p):
    sino = _half_weighted(_interpolate_rows(np.asarray(sub, dtype=np.float32), rows, row0), theta, geo)
    kw = dict(shape=geo["shape_yx"], pixel=geo["pixel"], filter=p["filter"], center=geo["center"])
    if p["algorithm"] == "gridrec" and geo["type"] == "fan":
        out = fourier.gridrec_fan(sino, theta, r_src=geo["r_src"], r_det=geo["r_det"], **kw)
    elif p["algorithm"] == "gridrec":
        out = fourier.gridrec(sino, theta, **kw)
    elif geo["type"] == "fan":
        out = fbp.fbp_fan(sino, theta, r_src=geo["r_src"], r_det=geo["r_det"], **kw)
    else:
        out = fbp.fbp_parallel(sino, theta, **kw)
    return _masked(out / np.float32(geo["col_pitch"]), geo)


def _masked(slices: np.ndarray, geo: dict) -> np.ndarray:
    """Zero the pixels outside the circle that every projection saw (they hold no measurement)."""
    slices[:, coverage.outside_circle(geo["shape_yx"], radius=geo["fov_pixels"])] = 0.0
    return slices


def _fdk_filter_block(block, theta, rows, geo, p):
    block = _half_weighted(np.asarray(block, dtype=np.float32), theta, geo)
    return fbp.fdk_filter(block, theta, rows=rows, r_src=geo["r_src"], r_det=geo["r_det"], center=geo["center"],
                      center_row=geo["center_row"], filter=p["filter"])


def _fdk_block(sub, theta, row0, z_rows, geo):
    out = fbp.fdk_backproject(np.asarray(sub), theta, row0=row0, z=z_rows, r_src=geo["r_src"], r_det=geo["r_det"],
                          center=geo["center"], center_row=geo["center_row"], shape=geo["shape_yx"],
                          pixel=geo["pixel"])
    return _masked(out / np.float32(geo["col_pitch"]), geo)


def _locate_axis(ctx, p, sino, theta, g, *, beam, center_row, r_src, r_det):
    """The rotation axis (:func:`.axis.locate`), reading only the rows it looks at."""
    n_rows, n_det = sino.shape[1], sino.shape[2]

    def read_rows(rows):
        (sub,) = ctx.compute([sino[:, list(rows), :]], label="centre")
        return np.asarray(sub, dtype=np.float32)

    return axis.locate(read_rows, theta, beam=beam, n_rows=n_rows, n_det=n_det, center_row=center_row,
                       requested=p.center, scan_center=g.get("center_col"), scan_half=g.get("half_acquisition"),
                       r_src=r_src, r_det=r_det)


# ---------------------------------------------------------------- the stage

def run(ctx: StageContext) -> dict:
    p: ReconstructParams = ctx.params
    src = ctx.input()
    group = src.group()
    attrs = dict(group.attrs)
    g = attrs.get("geometry")
    if not g:
        raise ctx.fail("the input has no 'geometry' attribute; feed it a preprocess stage's sinograms")
    sino = src.array("sinograms")
    theta = np.asarray(group["angles"][...], dtype=np.float64)
    n_angles, n_rows, n_det = sino.shape
    beam = g["type"]
    if p.algorithm == "gridrec" and beam == "cone":
        raise ctx.fail("needs a parallel- or fan-beam scan; this one is 'cone': use 'fdk'", key="algorithm")
    if p.algorithm == "fdk" and beam != "cone":
        raise ctx.fail(f"needs a cone-beam scan; this one is {beam!r}: use 'fbp'", key="algorithm")
    if p.algorithm == "fbp" and beam == "cone":
        raise ctx.fail("a cone-beam scan needs algorithm 'fdk'", key="algorithm")
    row_pitch, col_pitch = (float(v) for v in g["pixel_pitch_mm"])
    voxel = float(p.voxel_mm or g["voxel_size_mm"])
    nz, ny, nx = (int(v) for v in (p.shape or g["volume_shape"]))
    center_row = float(g.get("center_row", (n_rows - 1) / 2.0))
    r_src = float(g.get("source_origin_mm") or 0.0) / col_pitch
    r_det = float(g.get("origin_detector_mm") or 0.0) / col_pitch
    try:
        found = _locate_axis(ctx, p, sino, theta, g, beam=beam, center_row=center_row, r_src=r_src, r_det=r_det)
    except ValueError as e:
        if p.center == "auto":
            raise ctx.fail(f"finding the rotation axis: {e}; give center = COLUMN", key="center") from e
        raise ctx.fail(str(e), key="center") from e
    center = found.center
    try:
        coverage.check_center(center, n_det)
    except ValueError as e:
        if p.center is not None:
            raise ctx.fail(str(e), key="center") from e
        raise ctx.fail(f"the scan's center_col = {center:g}: {e}; give center = COLUMN") from e
    n_eff, center_eff = n_det, center  # the (padded) detector the kernels see
    if found.half_acquisition:  # weighted and zero-padded to the width the mirrored views reach
        n_eff = n_det + int(np.floor(abs(2 * center - (n_det - 1))))
        center_eff = center if found.half_acquisition == "right" else center + (n_eff - n_det)
        if not p.shape:
            wide = int(np.ceil(n_eff * (r_src / (r_src + r_det) if r_src > 0 else 1.0) * col_pitch / voxel))
            ny = nx = max(ny, nx, wide)
    fan = coverage.half_fan(n_eff, center_eff, r_src=r_src, r_det=r_det)
    try:
        coverage.check_angles(theta, min_arc=np.pi + 2 * fan, need=f"{p.algorithm!r} on a {beam}-beam scan")
    except ValueError as e:
        raise ctx.fail(f"the input's angles: {e}") from e
    if p.algorithm == "gridrec" and beam == "fan":
        try:
            coverage.check_uniform(theta, need="'gridrec' on a fan-beam scan (rebinning)")
        except ValueError as e:
            raise ctx.fail(f"the input's angles: {e}") from e
    magnification = 1.0 if beam == "parallel" else (r_src + r_det) / r_src
    z_mm = (np.arange(nz) - (nz - 1) / 2.0) * voxel
    rows_all = _slice_rows(z_mm, row_pitch=row_pitch, magnification=magnification, center_row=center_row)
    fov_mm = coverage.field_of_view(n_eff, center_eff, r_src=r_src, r_det=r_det) * col_pitch
    try:
        if p.shape:  # a shape the user gave must lie inside the scanned circle; the scan's own is masked to it
            coverage.check_field_of_view((ny, nx), voxel, fov_mm)
        coverage.check_rows(rows_all, n_rows, center_row=center_row, rows_per_slice=voxel * magnification / row_pitch)
    except ValueError as e:
        if p.shape:
            raise ctx.fail(f"{e} (voxel_mm = {voxel:g})", key="shape") from e
        raise ctx.fail(f"the scan's volume_shape {[nz, ny, nx]} of voxel_mm = {voxel:g}: {e}; give shape = [Z, Y, X]") from e
    geo = {"type": beam, "shape_yx": (ny, nx), "pixel": voxel / col_pitch, "center": center_eff,
           "center_row": center_row, "col_pitch": col_pitch, "r_src": r_src, "r_det": r_det,
           "fov_pixels": fov_mm / voxel, "half": {"center": center} if found.half_acquisition else None}
    pd = {"algorithm": p.algorithm, "filter": FilterSpec(p.filter, p.cutoff, p.order)}
    # a block of slices reads every angle and column of its rows: bound its bytes
    # (sinogram rows and slices, float32), so that a task's memory does not grow with the volume
    slice_bytes = (n_angles * n_eff + ny * nx) * 4
    per_chunk = int(p.slices_per_chunk or max(1, min(ctx.default_chunks((nz, ny, nx))[0],
                                                     BLOCK_BYTES // slice_bytes)))

    blocks = []
    if beam in ("parallel", "fan"):
        rows_all = np.clip(rows_all, 0, n_rows - 1)
        for z0 in range(0, nz, per_chunk):
            rows = rows_all[z0:z0 + per_chunk]
            r0 = int(np.floor(rows.min()))
            r1 = min(n_rows, int(np.floor(rows.max())) + 2)
            part = delayed(_recon_block, pure=True)(sino[:, r0:r1, :], theta, rows, r0, geo, pd)
            blocks.append(da.from_delayed(part, shape=(rows.size, ny, nx), dtype=np.float32))
    else:  # cone: weight and filter each row block once, then back-project slice blocks
        filtered = sino.map_blocks(
            lambda b, block_info=None: _fdk_filter_block(
                b, theta, np.arange(*block_info[0]["array-location"][1]), geo, pd),
            dtype=np.float32, chunks=(sino.chunks[0], sino.chunks[1], (n_eff,)))
        radius = np.hypot(nx, ny) / 2.0 * geo["pixel"]
        for z0 in range(0, nz, per_chunk):
            z_rows = z_mm[z0:z0 + per_chunk] / row_pitch  # heights in detector rows
            r0, r1 = fbp.cone_rows_needed(z_rows, radius=radius, r_src=r_src, r_det=r_det,
                                      center_row=center_row, n_rows=n_rows)
            part = delayed(_fdk_block, pure=True)(filtered[:, r0:r1, :], theta, r0, z_rows, geo)
            blocks.append(da.from_delayed(part, shape=(z_rows.size, ny, nx), dtype=np.float32))
    volume = da.concatenate(blocks, axis=0)
    origin = [-(n - 1) / 2.0 * voxel for n in (nz, ny, nx)]
    info = {"algorithm": p.algorithm, "filter": p.filter, "cutoff": p.cutoff,
            **({"order": p.order} if p.filter == "butterworth" else {}),
            "cutoff_convention": "fraction of the Nyquist frequency (ASTRA FilterD)",
            "fov_radius_mm": round(float(fov_mm), 6), **found.record(), "beam": beam, "unit": "1/mm"}
    # stored in the workflow's chunks, whatever the compute blocks: the stages
    # downstream then work on chunks of the same size at every volume size
    ctx.write_array("volume", volume, chunks=ctx.default_chunks((nz, ny, nx)), dtype="float32", main=True,
                    attrs=info, image={"axes": ("z", "y", "x"), "scale": [voxel] * 3, "translation": origin})
    grp = ctx.group()
    grp.attrs.update({"geometry": g, "reconstruction": info, **({"scanner": attrs["scanner"]}
                                                                   if "scanner" in attrs else {})})
    warnings = [f"rotation axis: {found.warning}"] if found.warning else []
    return {**info, "shape": [nz, ny, nx], "voxel_mm": voxel, "chunks": len(blocks),
            **({"warnings": warnings} if warnings else {})}


# ---------------------------------------------------------------- the centre preview

def preview_centres(inputs, params: ReconstructParams, out) -> list:
    """A strip of one slice reconstructed at trial centres about the stage's own (``ctflow preview WORKFLOW STAGE``).

    The estimate is the stage's centre as it would run (``auto`` found, a given column, or the
    scan's); each panel is the central detector row reconstructed with the stage's filter at
    ``estimate + offset`` (:data:`.axis_preview.OFFSETS`), titled with its column: a wrong centre
    shows as doubled edges and crescents. ``out`` is a ``.png``; a ``.json`` beside it holds the
    centres and how the estimate was found.
    """
    import json
    from pathlib import Path

    from ctflow.artifacts import open_zarr

    from .kernels.recon import axis_preview

    out = Path(out)
    if out.suffix.lower() != ".png":
        raise ValueError(f"-o {out}: the centre preview is a .png (a .json is written beside it)")
    group = open_zarr(Path(inputs["input"]))
    g = dict(group.attrs).get("geometry") or {}
    if not g:
        raise ValueError(f"{inputs['input']}: the input has no 'geometry'; feed it a preprocess stage's sinograms")
    sino, theta = group["sinograms"], np.asarray(group["angles"][...], dtype=np.float64)
    n_rows, n_det = sino.shape[1:]
    pitch = float(g["pixel_pitch_mm"][1])
    r_src, r_det = (float(g.get(k) or 0.0) / pitch for k in ("source_origin_mm", "origin_detector_mm"))
    center_row = float(g.get("center_row", (n_rows - 1) / 2.0))

    def read_rows(rows):
        return np.asarray(sino.get_orthogonal_selection((slice(None), list(rows), slice(None))), dtype=np.float32)

    found = axis.locate(read_rows, theta, beam=g["type"], n_rows=n_rows, n_det=n_det, center_row=center_row,
                        requested=params.center, scan_center=g.get("center_col"),
                        scan_half=g.get("half_acquisition"), r_src=r_src, r_det=r_det)
    row = int(np.clip(round(center_row), 0, n_rows - 1))
    rows = [row] if g["type"] != "cone" else list(range(max(0, row - 1), min(n_rows, row + 2)))
    trials = axis_preview.trial_slices(read_rows(rows), theta, found, beam=g["type"], r_src=r_src, r_det=r_det,
                                       center_row=center_row - rows[0],
                                       filter=FilterSpec(params.filter, params.cutoff, params.order))
    axis_preview.draw_strip(trials, found, out, title=f"detector row {row}")
    side = out.with_suffix(".json")
    side.write_text(json.dumps({"estimate": found.record(), "row": row, "warning": found.warning,
                                "trials": [{"center": c, "offset": off} for c, off, _ in trials]}, indent=1))
    return [out, side]


task = Task(
    name="reconstruct",
    version=VERSION,
    params=ReconstructParams,
    inputs={"input": "zarr/sinograms"},
    output="zarr/volume",
    run=run,
    libraries=("numpy", "numba", "finufft"),
    previews={"centre": preview_centres},
    headline=("center_col", "center_method", "center_confidence", "fov_radius_mm"),
    description="FBP (parallel, fan), gridrec (Fourier: parallel, fan) and FDK (cone) reconstruction in 1/mm",
)
