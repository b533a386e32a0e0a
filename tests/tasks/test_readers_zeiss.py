"""``format = "zeiss"``: an Xradia ``.txrm`` (an OLE compound file), every field checked by hand.

No package on PyPI writes OLE compound files from scratch (olefile only rewrites a stream in place at
its own length; ``cfb`` reads only), so :func:`write_ole` below is a minimal writer of the format
(MS-CFB version 3: 512-byte sectors, a mini stream for streams under 4096 bytes). olefile, which
ctflow reads with, reads it as it reads a scanner's file.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

FREE, END, FATSECT = 0xFFFFFFFF, 0xFFFFFFFE, 0xFFFFFFFD
SECTOR, MINI, CUTOFF = 512, 64, 4096


def _chain(fat: list[int], start: int, count: int) -> None:
    for k in range(count):
        fat[start + k] = start + k + 1 if k < count - 1 else END


def write_ole(path, streams: dict[str, bytes]) -> None:
    """An OLE compound file holding ``streams`` (``"Storage/Stream"`` names; storages made as needed)."""
    # the tree: (name, kind, children, data); kind 5 root, 1 storage, 2 stream
    root = {"name": "Root Entry", "kind": 5, "kids": {}, "data": b""}
    for full, data in streams.items():
        node = root
        *dirs, leaf = full.split("/")
        for d in dirs:
            node = node["kids"].setdefault(d, {"name": d, "kind": 1, "kids": {}, "data": b""})
        node["kids"][leaf] = {"name": leaf, "kind": 2, "kids": {}, "data": data}
    entries = []

    def number(node):
        node["id"] = len(entries)
        entries.append(node)
        for kid in node["kids"].values():
            number(kid)

    number(root)
    # the mini stream: small streams packed in 64-byte mini sectors, chained in the mini FAT
    mini, minifat = bytearray(), []
    for e in entries:
        if e["kind"] == 2 and len(e["data"]) < CUTOFF:
            count = max(1, math.ceil(len(e["data"]) / MINI))
            e["start"] = len(minifat)
            minifat += [0] * count
            _chain(minifat, e["start"], count)
            mini += e["data"].ljust(count * MINI, b"\0")
    big = [e for e in entries if e["kind"] == 2 and len(e["data"]) >= CUTOFF]
    n_dir = math.ceil(len(entries) * 128 / SECTOR)
    n_minifat = math.ceil(len(minifat) * 4 / SECTOR) if minifat else 0
    n_mini = math.ceil(len(mini) / SECTOR)
    n_big = [math.ceil(len(e["data"]) / SECTOR) for e in big]
    other = n_dir + n_minifat + n_mini + sum(n_big)
    n_fat = 1
    while n_fat * 128 < other + n_fat:
        n_fat += 1
    assert n_fat <= 109, "a test file this small needs no DIFAT sectors"
    fat = [FREE] * (n_fat * 128)
    for k in range(n_fat):
        fat[k] = FATSECT
    at = n_fat
    dir_start = at
    _chain(fat, at, n_dir)
    at += n_dir
    minifat_start = at if n_minifat else END
    _chain(fat, at, n_minifat)
    at += n_minifat
    root["start"], root["size"] = (at if n_mini else END), len(mini)
    _chain(fat, at, n_mini)
    at += n_mini
    for e, count in zip(big, n_big, strict=True):
        e["start"] = at
        _chain(fat, at, count)
        at += count
    for e in entries:
        if e["kind"] == 1:
            e["start"], e["size"] = 0, 0
        elif e["kind"] == 2:
            e["size"] = len(e["data"])

    def tree(kids):  # siblings as a binary search tree in CFB's order (length, then upper case)
        if not kids:
            return FREE
        kids = sorted(kids, key=lambda k: (len(k["name"]), k["name"].upper()))
        mid = len(kids) // 2
        kids[mid]["left"], kids[mid]["right"] = tree(kids[:mid]), tree(kids[mid + 1:])
        return kids[mid]["id"]

    for e in entries:
        e["child"] = tree(list(e["kids"].values()))
    root["left"] = root["right"] = FREE
    directory = bytearray()
    for e in entries:
        name = e["name"].encode("utf-16-le") + b"\0\0"
        directory += struct.pack("<64sHBBIII16sIQQIQ", name, len(name), e["kind"], 1, e.get("left", FREE),
                                 e.get("right", FREE), e["child"], b"\0" * 16, 0, 0, 0, e["start"], e["size"])
    directory = directory.ljust(n_dir * SECTOR, b"\0")
    for k in range(len(entries), n_dir * 4):  # unused entries
        directory[k * 128 + 68:k * 128 + 80] = struct.pack("<III", FREE, FREE, FREE)
    difat = [k for k in range(n_fat)] + [FREE] * (109 - n_fat)
    header = struct.pack("<8s16sHHHHH6sIIIIIIIII", bytes.fromhex("D0CF11E0A1B11AE1"), b"\0" * 16, 0x3E, 3,
                         0xFFFE, 9, 6, b"\0" * 6, 0, n_fat, dir_start, 0, CUTOFF, minifat_start, n_minifat,
                         END, 0) + struct.pack("<109I", *difat)
    body = struct.pack(f"<{len(fat)}I", *fat) + bytes(directory)
    body += struct.pack(f"<{len(minifat)}I", *minifat).ljust(n_minifat * SECTOR, b"\xff")
    body += bytes(mini).ljust(n_mini * SECTOR, b"\0")
    for e, count in zip(big, n_big, strict=True):
        body += e["data"].ljust(count * SECTOR, b"\0")
    with open(path, "wb") as f:
        f.write(header + body)


N, ROWS, COLS = 5, 40, 64  # images of 5120 bytes: regular sectors; the headers: the mini stream
PIXEL_UM, SOD, ODD = 12.5, 40.0, 120.0


def write_txrm(path, *, omit=(), cone=True):
    """A .txrm as an Xradia Versa writes it: uint16 images, a float32 reference, distances per image."""
    rng = np.random.default_rng(5)
    images = rng.integers(100, 20000, (N, ROWS, COLS)).astype("<u2")
    reference = rng.uniform(30000, 31000, (ROWS, COLS)).astype("<f4")
    angles = np.linspace(-90.0, 90.0, N).astype("<f4")
    streams = {"ImageInfo/NoOfImages": struct.pack("<I", N), "ImageInfo/ImageWidth": struct.pack("<I", COLS),
               "ImageInfo/ImageHeight": struct.pack("<I", ROWS), "ImageInfo/DataType": struct.pack("<I", 5),
               "ImageInfo/PixelSize": struct.pack("<f", PIXEL_UM), "ImageInfo/Angles": angles.tobytes(),
               "ImageInfo/XrayGeometry": struct.pack("<i", 1 if cone else 0),
               "ImageInfo/StoRADistance": np.full(N, -SOD, "<f4").tobytes(),
               "ImageInfo/DtoRADistance": np.full(N, ODD, "<f4").tobytes(),
               "ImageInfo/AcquisitionMode": struct.pack("<i", 0),
               "ReferenceData/DataType": struct.pack("<I", 10), "ReferenceData/Image": reference.tobytes(),
               "alignment/x-shifts": np.zeros(N, "<f4").tobytes(), "alignment/y-shifts": np.zeros(N, "<f4").tobytes()}
    for i in range(N):
        streams[f"ImageData{math.ceil((i + 1) / 100)}/Image{i + 1}"] = images[i].tobytes()
    for name in omit:
        streams.pop(name)
    write_ole(path, streams)
    return images, reference, angles.astype(np.float64)


def test_the_writer_is_read_by_olefile_as_dxchange_reads_it(tmp_path):
    import olefile

    images, reference, angles = write_txrm(tmp_path / "s.txrm")
    assert olefile.isOleFile(str(tmp_path / "s.txrm"))
    with olefile.OleFileIO(str(tmp_path / "s.txrm")) as ole:
        assert struct.unpack("<I", ole.openstream("ImageInfo/NoOfImages").read())[0] == N
        assert ole.get_size("ImageData1/Image3") == ROWS * COLS * 2
        got = np.frombuffer(ole.openstream("ImageData1/Image3").read(), "<u2").reshape(ROWS, COLS)
        np.testing.assert_array_equal(got, images[2])
        np.testing.assert_array_equal(np.frombuffer(ole.openstream("referencedata/image").read(), "<f4"),
                                      reference.ravel())


def test_txrm_images_reference_angles_and_cone_geometry(run_stage, tmp_path):
    images, reference, angles = write_txrm(tmp_path / "s.txrm")
    _, g = run_stage("load", {"format": "zeiss", "path": str(tmp_path / "s.txrm")}, chunks=(4, 8, 16))
    # Zeiss turns against ctflow (as CIL reads it): -theta, in reverse order with the images
    np.testing.assert_allclose(g["angles"][...], -np.deg2rad(angles[::-1]))
    np.testing.assert_array_equal(g["projections"][...], images[::-1])
    np.testing.assert_array_equal(g["flats"][...], reference[None])        # ReferenceData/Image
    assert g["flats"].dtype == np.float32
    assert g["darks"].shape == (1, ROWS, COLS) and not g["darks"][...].any()
    geom = dict(g.attrs)["geometry"]
    mag = (SOD + ODD) / SOD
    assert geom["type"] == "cone" and geom["source_origin_mm"] == SOD and geom["origin_detector_mm"] == ODD
    assert geom["pixel_pitch_mm"] == pytest.approx([PIXEL_UM / 1000 * mag] * 2)
    assert geom["voxel_size_mm"] == pytest.approx(PIXEL_UM / 1000)       # PixelSize is at the object
    assert geom["magnification"] == pytest.approx(mag) and geom["arc_deg"] == 180.0 + 45.0
    assert geom["center_col"] == (COLS - 1) / 2
    assert geom["as_loaded"]["rotation"] == "cw" and not geom["as_loaded"]["flip_cols"]
    scanner = dict(g.attrs)["scanner"]
    assert scanner["maker"] == "Zeiss" and "synthesised" in scanner["darks"] and "alignment_shifts" not in scanner


def test_a_parallel_txrm(run_stage, tmp_path):
    write_txrm(tmp_path / "s.txrm", cone=False)
    _, g = run_stage("load", {"format": "zeiss", "path": str(tmp_path / "s.txrm")})
    geom = dict(g.attrs)["geometry"]
    assert geom["type"] == "parallel" and geom["pixel_pitch_mm"] == pytest.approx([PIXEL_UM / 1000] * 2)


@pytest.mark.parametrize("omit,needle", [("ImageInfo/Angles", "no ImageInfo/Angles stream"),
                                         ("ImageInfo/PixelSize", "no ImageInfo/PixelSize stream"),
                                         ("ImageData1/Image5", "no ImageData1/Image5 stream")])
def test_a_missing_stream_is_one_line_naming_file_and_stream(run_stage, tmp_path, omit, needle):
    write_txrm(tmp_path / "bad.txrm", omit=(omit,))
    _, result = run_stage("load", {"format": "zeiss", "path": str(tmp_path / "bad.txrm")}, expect_ok=False)
    err = result.stages["scan"].error
    assert err and "\n" not in err and str(tmp_path / "bad.txrm") in err and needle in err, err


def test_not_an_ole_file(run_stage, tmp_path):
    (tmp_path / "x.txrm").write_bytes(b"plain text")
    _, result = run_stage("load", {"format": "zeiss", "path": str(tmp_path / "x.txrm")}, expect_ok=False)
    assert "not an OLE compound file" in result.stages["scan"].error
