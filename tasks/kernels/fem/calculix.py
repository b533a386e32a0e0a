"""CalculiX: write the Abaqus-style deck, run ``ccx``, read its ``.dat`` and ``.frd``.

The deck is written here rather than through meshio's Abaqus writer, which ccx
does not accept as is (it names hexahedra ``C3D8RH`` and writes coordinates wider
than ccx's 20-character fields). Elements are ``C3D8`` (full integration, the
same element as the built-in solver's) or ``C3D8I`` (incompatible modes, free of
shear locking in bending); both have VTK's node order. Nodes and
elements are numbered from 1 in mesh order. Elements of equal (E, ν, ρ) share
one material; densities are written in t/mm³, consistent with mm, N and MPa.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .femodel import G_PER_CM3_TO_T_PER_MM3, FEModel, FEModelError
from .materials import material_groups

JOB = "fem"
ELEMENTS = ("C3D8", "C3D8I")
NOT_FOUND = "ccx not found: install Debian's calculix-ccx (make install does it as root)"


class CalculixError(FEModelError):
    """ccx failed: the message carries ccx's own error lines."""


def ccx_path() -> str | None:
    """The ``ccx`` executable on PATH (or ``$CTFLOW_CCX``), or None."""
    return os.environ.get("CTFLOW_CCX") or shutil.which("ccx")


def _set_name(prefix: str, name: str) -> str:
    return (prefix + re.sub(r"[^A-Za-z0-9_]", "_", name)).upper()[:80]


def _id_lines(ids: np.ndarray, per_line: int = 16) -> str:
    ids = np.asarray(ids, dtype=np.int64) + 1
    rows = [", ".join(map(str, ids[i:i + per_line])) for i in range(0, len(ids), per_line)]
    return "\n".join(rows) + "\n"


def write_deck(model: FEModel, path: Path, *, analysis: str = "static", modes: int = 6,
               element: str = "C3D8") -> Path:
    """Write ``model`` as a CalculiX input deck.

    Parameters
    ----------
    model : the model (nodes in mm, forces in N, moduli in MPa)
    path : the ``.inp`` file to write
    analysis : ``"static"`` (one linear ``*STATIC`` step) or ``"modal"`` (``*FREQUENCY``)
    modes : how many eigenfrequencies, for modal analysis
    element : ccx's hexahedron, ``"C3D8"`` (full integration) or ``"C3D8I"`` (incompatible modes)

    Returns
    -------
    path
    """
    if element not in ELEMENTS:
        raise FEModelError(f"element = {element!r}: pick one of {', '.join(ELEMENTS)}")
    path = Path(path)
    pts = model.points
    n = len(pts)
    out: list[str] = [f"*HEADING\nctflow fem: linear elastic {element} model (mm, N, MPa, t)\n"]
    out.append("*NODE, NSET=NALL\n")
    ids = np.arange(1, n + 1)
    out.append("".join(f"{i:d}, {x:.12e}, {y:.12e}, {z:.12e}\n" for i, (x, y, z) in zip(ids, pts, strict=True)))
    out.append(f"*ELEMENT, TYPE={element}, ELSET=EALL\n")
    conn = model.cells + 1
    eids = np.arange(1, len(conn) + 1)
    out.append("".join(f"{e:d}, " + ", ".join(map(str, c)) + "\n" for e, c in zip(eids, conn.tolist(), strict=True)))
    for name, nodes in model.node_sets.items():
        out.append(f"*NSET, NSET={_set_name('N', name)}\n" + _id_lines(nodes))
    # one material per distinct (E, nu, rho)
    group, uniq = material_groups(model.E, model.nu, model.rho)
    for k, (E, nu, rho) in enumerate(uniq):
        elems = np.flatnonzero(group == k)
        out.append(f"*ELSET, ELSET=M{k + 1}\n" + _id_lines(elems))
        out.append(f"*MATERIAL, NAME=MAT{k + 1}\n*ELASTIC\n{E:.10e}, {nu:.10e}\n"
                   f"*DENSITY\n{rho * G_PER_CM3_TO_T_PER_MM3:.10e}\n")
        out.append(f"*SOLID SECTION, ELSET=M{k + 1}, MATERIAL=MAT{k + 1}\n")
    out.append("*STEP\n")
    out.append("*STATIC\n" if analysis == "static" else f"*FREQUENCY\n{int(modes)}\n")
    out.append("*BOUNDARY\n")
    for name, axes, value in model.constraints:
        for a in axes:
            out.append(f"{_set_name('N', name)}, {a + 1}, {a + 1}, {value:.12e}\n" if value
                       else f"{_set_name('N', name)}, {a + 1}, {a + 1}\n")
    if analysis == "static" and np.any(model.forces):
        out.append("*CLOAD\n")
        dofs = np.flatnonzero(model.forces)
        out.append("".join(f"{d // 3 + 1}, {d % 3 + 1}, {model.forces[d]:.12e}\n" for d in dofs))
    out.append("*NODE FILE\nU\n")
    if analysis == "static":
        out.append("*EL FILE\nS, E\n")
        if model.loaded_set is not None:
            out.append(f"*NODE PRINT, NSET={_set_name('N', model.loaded_set)}, TOTALS=ONLY\nRF\n")
    out.append("*END STEP\n")
    path.write_text("".join(out))
    return path


@dataclass
class CalculixResult:
    displacement: np.ndarray | None = None  # (P, 3) mm
    stress: np.ndarray | None = None  # (P, 6) MPa, nodal (extrapolated, averaged), XX YY ZZ XY YZ XZ
    reaction: np.ndarray | None = None  # (3,) N, total over the loaded set
    frequencies: np.ndarray | None = None  # (k,) Hz
    modes: list[np.ndarray] = field(default_factory=list)  # (P, 3) each
    seconds: float = 0.0
    stdout: str = ""


def run_ccx(deck: Path, *, timeout: float = 600.0, threads: int = 1) -> CalculixResult:
    """Run ``ccx`` on a deck and read its results.

    Parameters
    ----------
    deck : the ``.inp`` file; ccx runs in its directory and writes ``.dat``/``.frd`` beside it
    timeout : seconds before ccx is killed
    threads : OpenMP threads for ccx (``OMP_NUM_THREADS``)

    Raises
    ------
    CalculixError
        ccx is missing, ran past ``timeout``, or failed (with its ``*ERROR`` lines).
    """
    exe = ccx_path()
    if exe is None or not Path(exe).exists() and shutil.which(exe) is None:
        raise CalculixError(NOT_FOUND)
    deck = Path(deck)
    job = deck.with_suffix("")
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), CCX_NPROC_EQUATION_SOLVER=str(threads),
               CCX_NPROC_RESULTS=str(threads))
    t0 = time.perf_counter()
    try:
        proc = subprocess.run([exe, "-i", job.name], cwd=deck.parent, env=env, capture_output=True,
                              text=True, timeout=timeout)
    except subprocess.TimeoutExpired as e:
        raise CalculixError(f"ccx ran past its timeout of {timeout:g} s on {deck.name}") from e
    seconds = time.perf_counter() - t0
    text = (proc.stdout or "") + (proc.stderr or "")
    errors = error_lines(text)
    frd, dat = job.with_suffix(".frd"), job.with_suffix(".dat")
    if errors or proc.returncode != 0 or not frd.exists():
        detail = " | ".join(errors) or (text.strip().splitlines() or ["no output"])[-1]
        raise CalculixError(f"ccx failed on {deck.name} (exit {proc.returncode}): {detail}")
    result = CalculixResult(seconds=seconds, stdout=proc.stdout)
    blocks = read_frd(frd)
    disp = [v for k, v in blocks if k == "DISP"]
    stress = [v for k, v in blocks if k == "STRESS"]
    dat_text = dat.read_text() if dat.exists() else ""
    freqs = read_frequencies(dat_text)
    if freqs.size:
        result.frequencies = freqs
        result.modes = disp[-len(freqs):] if disp else []
    else:
        result.displacement = disp[-1] if disp else None
        result.stress = stress[-1] if stress else None
        result.reaction = read_total_force(dat_text)
    return result


def error_lines(text: str) -> list[str]:
    """ccx's ``*ERROR`` messages, each with the line that follows it."""
    lines = text.splitlines()
    found = []
    for i, line in enumerate(lines):
        if "*ERROR" in line.upper():
            msg = line.strip()
            nxt = lines[i + 1].strip() if i + 1 < len(lines) else ""
            if nxt and "*ERROR" not in nxt.upper():
                msg += " " + nxt
            found.append(msg)
    return found[:5]


def read_total_force(dat_text: str) -> np.ndarray | None:
    """The last ``total force (fx,fy,fz)`` of a ``.dat`` file, (3,) N, or None."""
    lines = dat_text.splitlines()
    found = None
    for i, line in enumerate(lines):
        if line.strip().lower().startswith("total force"):
            for nxt in lines[i + 1:]:
                if nxt.strip():
                    found = np.array([float(v) for v in nxt.split()[:3]])
                    break
    return found


def read_frequencies(dat_text: str) -> np.ndarray:
    """Eigenfrequencies (Hz, cycles per time) of a ``*FREQUENCY`` step's ``.dat``."""
    m = re.search(r"E I G E N V A L U E\s+O U T P U T", dat_text)
    if not m:
        return np.zeros(0)
    freqs = []
    started = False
    for line in dat_text[m.end():].splitlines():
        parts = line.split()
        if len(parts) >= 4 and parts[0].isdigit():
            started = True
            freqs.append(float(parts[3]))
        elif started and parts:
            break
    return np.array(freqs)


def read_frd(path: Path) -> list[tuple[str, np.ndarray]]:
    """Nodal result blocks of an ASCII ``.frd`` file: [(name, (P, ncomp) ndarray)], in file order.

    Nodes are assumed numbered 1..P (as :func:`write_deck` writes them). ``STRESS``
    and ``TOSTRAIN`` come as XX, YY, ZZ, XY, YZ, XZ.
    """
    blocks: list[tuple[str, np.ndarray]] = []
    name = None
    rows: list[tuple[int, list[float]]] = []
    ncomp = 0
    with open(path) as f:
        for line in f:
            key = line[:3]
            if line.startswith(" -4"):
                parts = line.split()
                name, ncomp, rows = parts[1], int(parts[2]), []
            elif key == " -1" and name is not None:
                node = int(line[3:13])
                body = line[13:].rstrip("\n")
                vals = [float(body[i:i + 12]) for i in range(0, len(body) - len(body) % 12, 12)]
                rows.append((node, vals))
            elif key == " -2" and name is not None and rows:
                body = line[13:].rstrip("\n")
                rows[-1][1].extend(float(body[i:i + 12]) for i in range(0, len(body) - len(body) % 12, 12))
            elif key == " -3" and name is not None:
                if rows:
                    n = max(r[0] for r in rows)
                    width = min(ncomp, min(len(r[1]) for r in rows)) if ncomp else len(rows[0][1])
                    arr = np.zeros((n, width))
                    for node, vals in rows:
                        arr[node - 1] = vals[:width]
                    blocks.append((name, arr[:, :3] if name == "DISP" else arr))
                name, rows = None, []
    return blocks
