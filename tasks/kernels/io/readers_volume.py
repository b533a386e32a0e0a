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


#: the fields a text header must give, by format (MetaImage "Key = value", NRRD "key: value")
HEADER_FIELDS = {".mha": ("NDims", "DimSize", "ElementType", "ElementDataFile"),
                 ".nrrd": ("type", "dimension", "sizes", "encoding")}


def _check_header(path: Path) -> None:
    """Name the field that a MetaImage or NRRD header lacks (ITK's own message says only that it failed)."""
    kind = {".mha": ".mha", ".mhd": ".mha", ".nrrd": ".nrrd", ".nhdr": ".nrrd"}.get(_suffix(path))
    if kind is None:
        return
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    if kind == ".nrrd":
        if not head.startswith(b"NRRD"):
            raise ValueError(f"{path}: not an NRRD file: it must start with the magic NRRD000x")
        text, sep = head.split(b"\n\n")[0], ":"
    else:
        text, sep = head.split(b"ElementDataFile")[0] + b"ElementDataFile =", "="
    keys = {line.split(sep)[0].strip().lower() for line in text.decode("latin-1").splitlines() if sep in line}
    for need in HEADER_FIELDS[kind]:
        if need.lower() not in keys:
            raise ValueError(f"{path}: the header has no {need}; a {kind} header needs "
                             f"{', '.join(HEADER_FIELDS[kind])}")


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
    _check_header(path)
    reader = sitk.ImageFileReader()
    reader.SetFileName(str(path))
    try:
        reader.ReadImageInformation()
    except RuntimeError as e:
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
        why = lines[-1].split("ERROR: ")[-1] if lines else "unreadable"
        raise ValueError(f"{path}: not a readable {_suffix(path)} volume ({why}); accepted: "
                         f"{', '.join(VOLUME_SUFFIXES)} files that ITK reads") from e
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
