"""Grey-scale morphology for segmentation: footprints, dilation, reconstruction, gradient.

Conventions
-----------
* **Footprints** are balls (``mode="3d"``) or discs in the (y, x) plane
  (``mode="2d"``, a ``(1, 2r+1, 2r+1)`` footprint) of radius ``r`` voxels:
  the offsets ``d`` with ``|d| <= r + 0.5``. A footprint of radius ``r``
  reaches ``r`` voxels, so a chunk-parallel filter needs a halo of ``r``
  along each axis it spans (:func:`halo`).
* **Borders:** every local filter here uses ``mode="nearest"``; the chunked
  wrappers add halos only between chunks (dask's ``boundary="none"``), so a
  chunked filter sees the same border as the single-array one and equals it
  exactly.
* **Reconstruction by erosion** of a marker ``m >= f`` over a mask ``f``
  iterates ``r <- max(erode(r), f)`` with the unit neighbourhood (26-connected
  in 3D, 8-connected in each slice in 2D) until nothing changes. It is done
  with Vincent's (1993) hybrid algorithm (a raster scan, an anti-raster scan,
  then a FIFO queue), compiled with numba. It only compares and copies
  values, so its result is exact, whatever the order of updates; that is what
  lets the chunked version (halo exchanges until nothing changes) equal it.
"""

from __future__ import annotations

import numba
import numpy as np
from scipy import ndimage as ndi

MODES = ("2d", "3d")


def footprint(radius: int, mode: str = "3d") -> np.ndarray:
    """Boolean ball (``"3d"``) or in-plane disc (``"2d"``) of ``radius`` voxels.

    Returns
    -------
    (2r+1, 2r+1, 2r+1) or (1, 2r+1, 2r+1) bool ndarray

    >>> footprint(1, "2d").astype(int)[0]
    array([[0, 1, 0],
           [1, 1, 1],
           [0, 1, 0]])
    """
    r = int(radius)
    if r < 0:
        raise ValueError(f"radius = {radius}: must be >= 0 voxels")
    if mode not in MODES:
        raise ValueError(f"mode = {mode!r}: must be one of {', '.join(MODES)}")
    c = np.arange(-r, r + 1)
    if mode == "2d":
        yy, xx = np.meshgrid(c, c, indexing="ij")
        return (yy**2 + xx**2 <= (r + 0.5) ** 2)[None]
    zz, yy, xx = np.meshgrid(c, c, c, indexing="ij")
    return zz**2 + yy**2 + xx**2 <= (r + 0.5) ** 2


def halo(radius: int, mode: str = "3d") -> tuple[int, int, int]:
    """The halo (z, y, x) in voxels that a footprint of ``radius`` needs."""
    r = int(radius)
    return (0, r, r) if mode == "2d" else (r, r, r)


def unit_footprint(mode: str = "3d") -> np.ndarray:
    """The full 3×3×3 (``"3d"``) or 1×3×3 (``"2d"``) neighbourhood."""
    return np.ones((1, 3, 3) if mode == "2d" else (3, 3, 3), dtype=bool)


def grey_dilation(volume: np.ndarray, *, radius: int, mode: str = "3d") -> np.ndarray:
    """Grey-scale dilation (maximum filter) over a ball or disc of ``radius`` voxels.

    Parameters
    ----------
    volume : (Z, Y, X) ndarray
    radius : int, voxels
    mode : "3d" | "2d"

    Returns
    -------
    (Z, Y, X) ndarray, same dtype
    """
    if radius == 0:
        return np.array(volume, copy=True)
    # the footprint's rows along x are runs [-w, w]: one running maximum along x for each half-width w,
    # then the maximum of those shifted by each (dz, dy) of the footprint; equal to
    # ndi.maximum_filter(volume, footprint=footprint(radius, mode), mode="nearest"), several times faster
    fp = footprint(radius, mode)
    r = int(radius)
    v = np.asarray(volume)
    pz = 0 if mode == "2d" else r
    padded = np.pad(v, ((pz, pz), (r, r), (r, r)), mode="edge")
    runs = {}
    out = None
    nz, ny, nx = v.shape
    for iz in range(fp.shape[0]):
        for iy in range(fp.shape[1]):
            row = fp[iz, iy]
            if not row.any():
                continue
            w = int(np.abs(np.nonzero(row)[0] - r).max())
            if w not in runs:
                runs[w] = ndi.maximum_filter1d(padded, size=2 * w + 1, axis=2, mode="nearest")[:, :, r:r + nx]
            part = runs[w][iz:iz + nz, iy:iy + ny]
            if out is None:
                out = part.copy()
            else:
                np.maximum(out, part, out=out)
    return out


def morphological_gradient(volume: np.ndarray, *, mode: str = "3d") -> np.ndarray:
    """Dilation minus erosion over the unit neighbourhood (halo 1 voxel).

    Returns
    -------
    (Z, Y, X) float32 ndarray, in the units of ``volume``
    """
    fp = unit_footprint(mode)
    v = np.asarray(volume, dtype=np.float32)
    return ndi.maximum_filter(v, footprint=fp, mode="nearest") - ndi.minimum_filter(v, footprint=fp, mode="nearest")


def _offsets(shape_p: tuple[int, int, int], mode: str) -> tuple[np.ndarray, np.ndarray]:
    """Flat offsets of the unit neighbours in a padded array: (earlier, later) in raster order."""
    _, ny, nx = shape_p
    offs = []
    for dz in ((0,) if mode == "2d" else (-1, 0, 1)):
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if dz or dy or dx:
                    offs.append((dz * ny + dy) * nx + dx)
    offs = np.array(sorted(offs), dtype=np.int64)
    return offs[offs < 0], offs[offs > 0]


@numba.njit(cache=True, nogil=True, inline="always")
def _scan_row(J, I, row, base, nx, offs, forward):  # noqa: E741
    """One row of a scan: the maximum over the neighbours in rows already scanned (contiguous streams),
    then one sequential pass that takes the row's own previous voxel, capped by ``I``."""
    for x in range(1, nx - 1):
        row[x] = J[base + x]
    for o in offs:
        for x in range(1, nx - 1):
            v = J[base + x + o]
            if v > row[x]:
                row[x] = v
    prev = J[base] if forward else J[base + nx - 1]
    for i in range(1, nx - 1):
        x = i if forward else nx - 1 - i
        m = row[x]
        if prev > m:
            m = prev
        if m > I[base + x]:
            m = I[base + x]
        J[base + x] = m
        prev = m


@numba.njit(cache=True, nogil=True, inline="always")
def _push(queue, head, size, p):
    """Append ``p`` to the ring buffer ``queue`` (grown when full): returns ``(queue, head, size)``."""
    cap = queue.size
    if size == cap:
        bigger = np.empty(cap * 2, dtype=np.int64)
        for k in range(size):
            bigger[k] = queue[(head + k) % cap]
        queue = bigger
        head = 0
        cap *= 2
    queue[(head + size) % cap] = p
    return queue, head, size + 1


@numba.njit(cache=True, nogil=True)
def _fifo(J, I, queue, head, size, neighbours, budget):  # noqa: E741
    """Vincent's FIFO phase: raise the neighbours of queued voxels, queueing those that rise.

    Stops after ``budget`` pops and returns False (``J`` is then between its
    start and the result); True when the queue ran empty.
    """
    pops = 0
    while size > 0:
        pops += 1
        if pops > budget:
            return False
        p = queue[head]
        head = (head + 1) % queue.size
        size -= 1
        jp = J[p]
        for o in neighbours:
            q = p + o
            if J[q] < jp and J[q] != I[q]:
                J[q] = jp if jp < I[q] else I[q]
                queue, head, size = _push(queue, head, size, q)
    return True


@numba.njit(cache=True, nogil=True)
def _reconstruct_dilation_flat(J, I, nz, ny, nx, before, after):  # noqa: E741
    """In place: J <- reconstruction by dilation of J under I (padded flat arrays, J <= I).

    Vincent's hybrid algorithm: a raster and an anti-raster scan, then the
    FIFO phase from the voxels that can still raise a later neighbour. The
    scans go row by row (:func:`_scan_row`).
    """
    up = before[before != -1]  # neighbours in rows scanned before this one
    down = after[after != 1]
    row = np.empty(nx, dtype=J.dtype)
    flag = np.zeros(nx, dtype=np.bool_)
    for z in range(1, nz - 1):
        for y in range(1, ny - 1):
            _scan_row(J, I, row, (z * ny + y) * nx, nx, up, True)
    queue = np.empty(1 << 16, dtype=np.int64)
    head = 0
    size = 0
    for z in range(nz - 2, 0, -1):
        for y in range(ny - 2, 0, -1):
            base = (z * ny + y) * nx
            _scan_row(J, I, row, base, nx, down, False)
            # a voxel goes into the queue when it can still raise a later neighbour (branch-free per row)
            for x in range(1, nx - 1):
                flag[x] = False
            for o in after:
                for x in range(1, nx - 1):
                    q = base + x + o
                    flag[x] |= (J[q] < J[base + x]) & (J[q] < I[q])
            for x in range(nx - 2, 0, -1):
                if flag[x]:
                    queue, head, size = _push(queue, head, size, base + x)
    _fifo(J, I, queue, head, size, np.concatenate((before, after)), 1 << 62)  # no budget


@numba.njit(cache=True, nogil=True)
def _propagate_dilation_flat(J, I, seeds, before, after, budget):  # noqa: E741
    """In place: the FIFO phase of :func:`_reconstruct_dilation_flat` from ``seeds`` (flat indices).

    Stops after ``budget`` pops and returns False: a long cascade is cheaper
    for the scans, and ``J`` is by then between its start and the result.
    """
    queue = np.empty(max(1 << 16, 2 * seeds.size), dtype=np.int64)
    for k in range(seeds.size):
        queue[k] = seeds[k]
    return _fifo(J, I, queue, 0, seeds.size, np.concatenate((before, after)), budget)


class ErosionState:
    """A box under grey-scale reconstruction by erosion, kept so that it can be updated when its border changes.

    The chunked reconstruction keeps one per chunk (the chunk plus its halo)
    between rounds: when a neighbour's border falls, :meth:`lower` writes the
    new halo values and :meth:`propagate` runs only the propagation from the
    voxels that fell, with the result of a full run.

    Parameters
    ----------
    marker, mask : (Z, Y, X) ndarrays as for :func:`reconstruct_by_erosion`
    mode : "3d" | "2d"
    """

    def __init__(self, marker: np.ndarray, mask: np.ndarray, *, mode: str = "3d"):
        marker = np.asarray(marker)
        mask = np.asarray(mask)
        if marker.shape != mask.shape or marker.ndim != 3:
            raise ValueError(f"marker {marker.shape} and mask {mask.shape}: must be the same (Z, Y, X) shape")
        if mode not in MODES:
            raise ValueError(f"mode = {mode!r}: must be one of {', '.join(MODES)}")
        self.dtype = mask.dtype if mask.dtype.kind == "f" else np.dtype(np.float64)
        self.shape = mask.shape
        # work on negated values (erosion = -dilation(-x)); negation is exact
        self._J = np.pad(-np.maximum(marker.astype(self.dtype), mask.astype(self.dtype)), 1,
                         constant_values=-np.inf)
        self._I = np.pad(-mask.astype(self.dtype), 1, constant_values=-np.inf)
        self._before, self._after = _offsets(self._J.shape, mode)
        self._seeds: list[np.ndarray] = []

    @property
    def nbytes(self) -> int:
        return self._J.nbytes + self._I.nbytes

    @property
    def voxels(self) -> int:
        """Voxels held, the one-voxel padding included."""
        return self._J.size

    def _padded(self, region) -> tuple[slice, ...]:
        return tuple(slice((r.start or 0) + 1, (n if r.stop is None else r.stop) + 1)
                     for r, n in zip(region, self.shape, strict=True))

    def result(self, region: tuple[slice, ...] | None = None) -> np.ndarray:
        """The current values (of ``region``, step-1 slices of the box), a new array."""
        region = tuple(slice(None) for _ in self.shape) if region is None else region
        return np.ascontiguousarray(-self._J[self._padded(region)])

    def values(self, where: np.ndarray) -> np.ndarray:
        """The current values of the voxels ``where`` ((Z, Y, X) bool over the box), in raster order."""
        return -self._J[tuple(slice(1, n + 1) for n in self.shape)][where]

    def seed(self, seeds: np.ndarray) -> None:
        """Mark the voxels ``seeds`` ((Z, Y, X) bool) as changed: the next :meth:`propagate` starts from them."""
        flat = np.flatnonzero(np.pad(np.asarray(seeds, dtype=bool), 1).ravel()).astype(np.int64)
        self._seeds.append(flat)

    def lower(self, region: tuple[slice, ...], values: np.ndarray) -> int:
        """Lower ``region`` (step-1 slices) to ``values`` where they are lower; mark those voxels: how many."""
        padded = self._padded(region)
        view = self._J[padded]
        new = -np.asarray(values, dtype=self.dtype)
        fell = new > view
        if not fell.any():
            return 0
        view[fell] = new[fell]
        idx = np.nonzero(fell)
        self._seeds.append(np.ravel_multi_index(tuple(i + s.start for i, s in zip(idx, padded, strict=True)),
                                                self._J.shape).astype(np.int64))
        return len(idx[0])

    def reconstruct(self) -> None:
        """Run the whole hybrid algorithm (from the current values, which lie between the start and the result)."""
        self._seeds = []
        _reconstruct_dilation_flat(self._J.ravel(), self._I.ravel(), *self._J.shape, self._before, self._after)

    def propagate(self) -> None:
        """The propagation from the marked voxels; a long one hands over to :meth:`reconstruct`."""
        flat = np.concatenate(self._seeds) if self._seeds else np.zeros(0, dtype=np.int64)
        self._seeds = []
        if not flat.size:
            return
        size = self._J.size
        if not _propagate_dilation_flat(self._J.ravel(), self._I.ravel(), flat, self._before, self._after,
                                        flat.size + size // 10):
            self.reconstruct()


def reconstruct_by_erosion(marker: np.ndarray, mask: np.ndarray, *, mode: str = "3d",
                           seeds: np.ndarray | None = None) -> np.ndarray:
    """Grey-scale reconstruction by erosion of ``marker`` over ``mask``.

    Parameters
    ----------
    marker : (Z, Y, X) ndarray
        The start, ``>= mask`` everywhere (a grey-scale dilation of ``mask``).
    mask : (Z, Y, X) ndarray
        The lower bound (the volume itself).
    mode : "3d" (26-connected) | "2d" (8-connected within each z slice)
    seeds : (Z, Y, X) bool ndarray, optional
        For an update: ``marker`` is already reconstructed except that the
        voxels ``seeds`` have changed (a chunk whose halo was refreshed); only
        the propagation from them runs, with the same result as a full run.

    Returns
    -------
    (Z, Y, X) ndarray, dtype of ``mask``: the largest image ``r`` with
    ``mask <= r <= marker`` and ``r = max(erode(r), mask)``; it equals
    ``skimage.morphology.reconstruction(marker, mask, method="erosion")``
    with a unit footprint.

    >>> f = np.array([[[1, 1, 1, 1, 1], [1, 3, 3, 3, 1], [1, 3, 0, 3, 1], [1, 3, 3, 3, 1], [1, 1, 1, 1, 1]]], float)
    >>> reconstruct_by_erosion(np.full_like(f, 3), f, mode="2d")[0, 2]
    array([1., 3., 3., 3., 1.])
    """
    state = ErosionState(marker, mask, mode=mode)
    if seeds is None:
        state.reconstruct()
    else:
        state.seed(seeds)
        state.propagate()
    return state.result()


def fill_holes(mask: np.ndarray, *, mode: str = "3d") -> np.ndarray:
    """Fill the background regions of ``mask`` that do not reach the array's border.

    Background connectivity is 6 (3D) or 4 (each slice, 2D).
    """
    mask = np.asarray(mask, dtype=bool)
    if mode == "2d":
        out = np.empty_like(mask)
        for z in range(mask.shape[0]):
            out[z] = ndi.binary_fill_holes(mask[z])
        return out
    return ndi.binary_fill_holes(mask)


def lifted_holes(mask: np.ndarray, filled: np.ndarray, grey: np.ndarray, volume: np.ndarray, *,
                 radius: int) -> np.ndarray:
    """``mask`` with those of the holes that ``filled`` closed which the closing by reconstruction lifted.

    A hole is a connected piece (6-connected) of ``filled & ~mask``; it is
    kept when more than half of its voxels stand higher in ``grey`` (the
    closing by reconstruction, over a ball of ``radius``) than in
    ``volume``, or when it has fewer voxels than that ball (a pit of the
    noise or of the texture itself, inside the object). Marrow holds a texture
    (trabeculae) that the closing bridged, so it was lifted; a cavity of
    plain tissue (a brain in a skull) has no pits for the closing to fill,
    and stays what it is: envelope. Marrow and tissue can have one density;
    they differ in what they hold.

    Parameters
    ----------
    mask, filled : (Z, Y, X) bool, ``filled`` a superset of ``mask``
    grey, volume : (Z, Y, X) float, the closed volume and the volume
    """
    holes = np.asarray(filled) & ~np.asarray(mask)
    if not holes.any():
        return np.asarray(filled)
    lab, n = ndi.label(holes)
    total = np.bincount(lab.ravel(), minlength=n + 1)
    lifted = np.bincount(lab[np.asarray(grey) > np.asarray(volume)], minlength=n + 1)
    return np.asarray(mask) | kept_holes(total, lifted, radius=radius)[lab]


def kept_holes(total: np.ndarray, lifted: np.ndarray, *, radius: int) -> np.ndarray:
    """(n + 1,) bool: the holes 0..n (voxels ``total``, of which ``lifted`` lifted) that :func:`lifted_holes`
    keeps filled; row 0 (no hole) is False."""
    keep = (2 * np.asarray(lifted) > total) | (np.asarray(total) < int(footprint(radius, "3d").sum()))
    keep[0] = False
    return keep
