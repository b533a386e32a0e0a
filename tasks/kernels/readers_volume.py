"""Reconstructed volumes in NRRD/NHDR, MetaImage (MHA/MHD) and NIfTI, through SimpleITK.

ITK's geometry is in (x, y, z) and millimetres: ``spacing``, ``origin`` (the
first voxel's centre) and ``direction`` (the axes' directions, a 3 x 3 matrix
by rows). The reader reads the header alone, then a slab of slices at a time
(``ImageFileReader`` with ``SetExtractIndex``/``SetExtractSize``, streamed from
disk for uncompressed MetaImage, NRRD and NIfTI; ITK reads a compressed file
whole and hands back the slab).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .readers import Source

__all__ = ["VOLUME_SUFFIXES", "open_volume", "read_slabs"]

VOLUME_SUFFIXES = (".nrrd", ".nhdr", ".mha", ".mhd", ".nii", ".nii.gz")


def _suffix(path: Path) -> str:
    name = path.name.lower()
    return ".nii.gz" if name.endswith(".nii.gz") else path.suffix.lower()


def read_slabs(path: str, shape: tuple[int, int, int], a0: int, a1: int) -> np.ndarray:
    """Slices ``a0:a1`` of the volume at ``path``, ``(a1 - a0, ny, nx)``."""
    import SimpleITK as sitk

    reader = sitk.ImageFileReader()
    reader.SetFileName(path)
    reader.SetExtractIndex([0, 0, int(a0)])
    reader.SetExtractSize([int(shape[2]), int(shape[1]), int(a1 - a0)])
    return sitk.GetArrayFromImage(reader.Execute())


def open_volume(path: Path) -> tuple[Source, dict]:
    """The volume at ``path`` as a lazily read ``(nz, ny, nx)`` :class:`Source`, and its geometry.

    Returns
    -------
    source : Source
    geometry : dict
        ``spacing_mm`` and ``origin_mm`` as ``[z, y, x]``, ``direction`` (9
        numbers, ITK's (x, y, z) matrix by rows) and ``identity`` (whether the
        direction is the identity).

    Raises
    ------
    ValueError
        One line naming the file and what is wrong.
    """
    import SimpleITK as sitk

    if _suffix(path) not in VOLUME_SUFFIXES:
        raise ValueError(f"{path}: format 'volume' reads {', '.join(VOLUME_SUFFIXES)} files; for DICOM use "
                         "format 'dicom', for TIFF slices 'tiff-volume'")
    reader = sitk.ImageFileReader()
    reader.SetFileName(str(path))
    try:
        reader.ReadImageInformation()
    except RuntimeError as e:
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
        why = next((ln for ln in lines if "description" in ln.lower()), lines[-1] if lines else "")
        raise ValueError(f"{path}: not a readable {_suffix(path)} volume ({why.removeprefix('Description: ')})") from e
    if reader.GetDimension() != 3:
        raise ValueError(f"{path}: the image has {reader.GetDimension()} dimensions; a volume has 3")
    if reader.GetNumberOfComponents() != 1:
        raise ValueError(f"{path}: {reader.GetNumberOfComponents()} components per voxel; a volume has one "
                         "(scalar voxels)")
    nx, ny, nz = (int(v) for v in reader.GetSize())
    spacing = [float(v) for v in reader.GetSpacing()]
    if min(spacing) <= 0:
        raise ValueError(f"{path}: spacing {spacing} (x, y, z); voxel sizes must be positive")
    sample = read_slabs(str(path), (nz, ny, nx), 0, 1)
    direction = [float(v) for v in reader.GetDirection()]
    geometry = {"spacing_mm": spacing[::-1], "origin_mm": [float(v) for v in reader.GetOrigin()][::-1],
                "direction": direction, "identity": bool(np.allclose(direction, np.eye(3).ravel(), atol=1e-9))}
    return Source(str(path), (nz, ny, nx), sample.dtype, read_slabs, (str(path), (nz, ny, nx))), geometry
