"""The chunk-parallel layer of the segment stage: the segmentation kernels on dask arrays, one module per part.

It runs the NumPy kernels of :mod:`..kernels.segment.morphology`,
:mod:`..kernels.segment.watershed` and :mod:`..kernels.segment.labels` (which know nothing of
dask) so that the stage's result equals
:func:`.kernels.segment.watershed.segment_array`'s on one array:

* local operators (:mod:`.local`) run with ``map_overlap``, ``boundary="none"``
  and a halo derived from their footprint (:func:`.morphology.halo`): exact;
* histograms, sizes and tables (:mod:`.reductions`, :mod:`.tables`) are
  per-chunk counts summed: exact;
* grey-scale reconstruction (:mod:`.reconstruction`) iterates a per-block
  reconstruction with a one-voxel halo until no block changes: exact, because
  every value read lies between the true result and the start, and a round
  without changes is a fixed point. Blocks are whole chunks merged up to
  :data:`.reconstruction.RECON_BLOCK_VOXELS` (at least one block per worker,
  as near cubes as the chunks allow: the rounds follow the grid's longest side).
  Each round is one compute; only the blocks next to a changed border run
  again, on the worker that keeps their state in memory (or, beyond its
  budget, their halo's values), and they only propagate from the halo voxels
  that fell (read from their neighbours' faces);
* the distance markers (:mod:`.distance`) are flooded per connected component:
  a component inside one chunk by that chunk's task, the others in their
  boxes; look-ups read a few times are read by the tasks from the chunk
  labels (:class:`.labelling.LabelSource`) instead of being stored, and
  halo'd passes run on merged blocks read straight from zarr
  (:func:`.local.map_grown`); thin objects (:mod:`.thin`) are joined by a
  look-up made from per-chunk tables of the dense mask's components: exact;
* the 3D markers (:mod:`.markers`) are found on slabs of whole slices and
  linked with tables summed over slabs and slab faces: exact;
* connected components (:mod:`.labelling`) label each chunk in one pass that
  also stores its border planes, sizes and tables (:func:`label_chunks`), then
  join labels across chunk faces with union-find (:func:`components`): exact
  up to numbering;
* the watershed (:mod:`.flooding`) floods each chunk plus a halo of
  ``watershed_halo`` voxels from the global markers: an approximation,
  measured in the tests;
* :func:`segment` (:mod:`.pipeline`) chains them.

Intermediate arrays go to zarr under a scratch directory (:class:`Executor`,
:mod:`.executor`), so a worker holds a few chunks with their halos, never the
volume.

The sizes that bound a task's memory live in the module that reads them
(patch them there): :data:`.executor.SLAB_BYTES`,
:data:`.reconstruction.RECON_BLOCK_VOXELS`, :data:`.reconstruction.STATE_BYTES`.
"""

from .executor import Executor, slabs_of
from .flooding import watershed
from .labelling import (
    CROSS_3D,
    Labelled,
    chunk_pairs,
    components,
    distinct_pairs,
    drop_fragments,
    fill_holes,
    fill_slices,
    label_chunks,
    lifted_holes,
    union_lut,
)
from .local import erosion, gradient, grey_dilation
from .markers import markers_3d
from .pipeline import peel_levels, segment
from .reconstruction import closing_by_reconstruction, recon_factors, reconstruct_by_erosion
from .reductions import histogram, histograms, sizes

__all__ = [
    "CROSS_3D", "Executor", "Labelled", "chunk_pairs", "closing_by_reconstruction", "components",
    "distinct_pairs", "drop_fragments", "erosion", "fill_holes", "fill_slices", "gradient", "grey_dilation",
    "histogram", "histograms", "label_chunks", "lifted_holes", "markers_3d", "peel_levels", "recon_factors",
    "reconstruct_by_erosion", "segment", "sizes", "slabs_of", "union_lut", "watershed",
]
