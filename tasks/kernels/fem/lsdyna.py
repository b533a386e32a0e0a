"""LS-DYNA: write a model as a keyword deck (``.k``) for one implicit static step.

Fixed-width fields as the keyword manual gives them: ``*NODE`` in 8 + 3 × 16
columns, ``*ELEMENT_SOLID`` in 8-column integers (the one-card form, EID, PID
and N1..N8), every other card in 10-column fields (``*DEFINE_CURVE`` points in
20). Numbers are written at the most precision their field holds (a modulus in
10 columns keeps 6 or 7 significant digits). Lines starting with ``$`` are
comments naming the fields.

The deck holds ``*KEYWORD``, ``*TITLE``; ``*CONTROL_TERMINATION`` (end time 1),
``*CONTROL_IMPLICIT_GENERAL`` (IMFLAG = 1, one step of DT0 = 1) and
``*CONTROL_IMPLICIT_SOLUTION`` (NSOLVR = 1, linear); ``*NODE``; one ``*PART``,
``*MAT_ELASTIC`` per distinct (E, ν, ρ) (the CalculiX deck's materials, a
density mapping's modulus bins) sharing one ``*SECTION_SOLID``; ``*ELEMENT_SOLID``;
``*SET_NODE_LIST_TITLE`` per node set (the title is the set's name);
``*BOUNDARY_SPC_SET`` for fixed sets; ``*BOUNDARY_PRESCRIBED_MOTION_SET``
(VAD = 2, displacement) scaled from the ramp ``*DEFINE_CURVE`` 1, (0, 0) to
(1, 1), for displaced sets; ``*LOAD_NODE_POINT`` on the same curve for nodal
forces; ``*DATABASE_SPCFORC`` for the reactions; ``*END``.

LS-DYNA's hexahedron node order is VTK's (N1-N4 one face, N5-N8 the opposite
face, Ni+4 above Ni), so cells are written as they are. Units: mm, N, MPa, and
t/mm³ for densities (converted from g/cm³), s for time.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .femodel import G_PER_CM3_TO_T_PER_MM3, FEModel, FEModelError
from .materials import material_groups

ELFORMS = {2: "fully integrated selectively reduced", -1: "fully integrated, poor aspect ratio (efficient)",
           -2: "fully integrated, poor aspect ratio (accurate)", 1: "constant stress, one point"}
TITLE = "ctflow fem: linear elastic hexahedra, implicit static (mm, N, MPa, t/mm^3)"


def fixed_float(x: float, width: int) -> str:
    """``x`` right-aligned in ``width`` columns, with as many significant digits as fit.

    >>> fixed_float(17000.0, 10), fixed_float(1.23456789e-9, 10), fixed_float(3.7938566e-10, 10)
    ('    17000.', '1.23457e-9', '.379386e-9')
    """
    x = float(x)
    if not np.isfinite(x):
        raise FEModelError(f"LS-DYNA deck: {x} cannot be written")
    if x == 0.0:
        return "0.0".rjust(width)
    for digits in range(min(width - 1, 17), 0, -1):
        for text in _float_forms(x, digits):
            if len(text) <= width:
                return text.rjust(width)
    raise FEModelError(f"LS-DYNA deck: {x!r} does not fit {width} columns")


def _float_forms(x: float, digits: int) -> list[str]:
    """``x`` to ``digits`` significant digits: plain or with a short exponent, and as ``.ddde-n``."""
    text = f"{x:.{digits}g}"
    if "e" not in text:
        return [text if "." in text else text + "."]
    mantissa, exponent = text.split("e")
    sign, first, rest = ("-" if x < 0 else ""), mantissa.lstrip("-")[0], mantissa.lstrip("-")[2:]
    return [f"{mantissa}e{int(exponent)}", f"{sign}.{first}{rest}e{int(exponent) + 1}"]


def fixed_int(n: int, width: int) -> str:
    text = str(int(n))
    if len(text) > width:
        raise FEModelError(f"LS-DYNA deck: id {n} does not fit {width} columns")
    return text.rjust(width)


def _card(*fields: str) -> str:
    return "".join(fields).rstrip() + "\n"


def _comment(width: int, *names: str) -> str:
    return "$#" + "".join(n.rjust(width) for n in names)[2:] + "\n"


def write_k(model: FEModel, path: str | Path, *, elform: int = 2) -> Path:
    """Write ``model`` as an LS-DYNA keyword deck: one linear implicit static step.

    Parameters
    ----------
    model : the model (nodes in mm, (C, 8) VTK hexahedra, moduli in MPa, forces in N)
    path : the ``.k`` file to write
    elform : ``*SECTION_SOLID`` ELFORM: 2 (fully integrated selectively reduced,
        the default), -1 or -2 (fully integrated for poor aspect ratios), 1 (one point)

    Returns
    -------
    path
    """
    if elform not in ELFORMS:
        raise FEModelError(f"LS-DYNA deck: elform {elform}: pick one of "
                           + ", ".join(f"{k} ({v})" for k, v in ELFORMS.items()))
    path = Path(path)
    i10, f10 = (lambda n: fixed_int(n, 10)), (lambda x: fixed_float(x, 10))
    out = ["*KEYWORD\n", "*TITLE\n", TITLE[:80] + "\n"]
    out += ["*CONTROL_TERMINATION\n", _comment(10, "endtim"), _card(f10(1.0))]
    out += ["*CONTROL_IMPLICIT_GENERAL\n", _comment(10, "imflag", "dt0"), _card(i10(1), f10(1.0))]
    out += ["*CONTROL_IMPLICIT_SOLUTION\n", _comment(10, "nsolvr"), _card(i10(1))]
    out += ["*DATABASE_SPCFORC\n", _comment(10, "dt", "binary"), _card(f10(1.0), i10(1))]
    out += ["*DATABASE_BINARY_D3PLOT\n", _comment(10, "dt"), _card(f10(1.0))]

    out += ["*NODE\n", "$#   nid" + "".join(n.rjust(16) for n in ("x", "y", "z")) + "\n"]
    out += [fixed_int(i + 1, 8) + "".join(fixed_float(c, 16) for c in p) + "\n"
            for i, p in enumerate(model.points)]

    part, uniq = material_groups(model.E, model.nu, model.rho)
    out += ["*SECTION_SOLID\n", _comment(10, "secid", "elform"), _card(i10(1), i10(elform))]
    for k, (E, nu, rho) in enumerate(uniq):
        heading = f"MAT{k + 1}: E = {E:.6g} MPa, nu = {nu:.6g}, rho = {rho:.6g} g/cm3"
        out += ["*PART\n", heading[:70] + "\n",
                _comment(10, "pid", "secid", "mid"), _card(i10(k + 1), i10(1), i10(k + 1))]
        out += ["*MAT_ELASTIC\n", _comment(10, "mid", "ro", "e", "pr"),
                _card(i10(k + 1), f10(rho * G_PER_CM3_TO_T_PER_MM3), f10(E), f10(nu))]

    out += ["*ELEMENT_SOLID\n", _comment(8, "eid", "pid", *(f"n{j}" for j in range(1, 9)))]
    conn = np.asarray(model.cells) + 1
    out += ["".join(fixed_int(v, 8) for v in (e + 1, part[e] + 1, *conn[e])) + "\n" for e in range(len(conn))]

    set_ids = {}
    for name, nodes in model.node_sets.items():
        sid = set_ids[name] = len(set_ids) + 1
        ids = np.asarray(nodes) + 1
        out += ["*SET_NODE_LIST_TITLE\n", str(name)[:80] + "\n", _comment(10, "sid"), _card(i10(sid))]
        out += [_card(*(i10(n) for n in ids[j:j + 8])) for j in range(0, len(ids), 8)]

    out += ["*DEFINE_CURVE\n", _comment(10, "lcid"), _card(i10(1)),
            _comment(20, "a1", "o1"), _card(fixed_float(0.0, 20), fixed_float(0.0, 20)),
            _card(fixed_float(1.0, 20), fixed_float(1.0, 20))]
    for name, axes, value in model.constraints:
        sid = set_ids[name]
        if value == 0.0:
            flags = [i10(1 if a in axes else 0) for a in range(3)]
            out += ["*BOUNDARY_SPC_SET\n", _comment(10, "nsid", "cid", "dofx", "dofy", "dofz"),
                    _card(i10(sid), i10(0), *flags)]
        else:
            for a in axes:
                out += ["*BOUNDARY_PRESCRIBED_MOTION_SET\n", _comment(10, "nsid", "dof", "vad", "lcid", "sf"),
                        _card(i10(sid), i10(a + 1), i10(2), i10(1), f10(value))]
    dofs = np.flatnonzero(model.forces)
    if dofs.size:
        out += ["*LOAD_NODE_POINT\n", _comment(10, "nid", "dof", "lcid", "sf")]
        out += [_card(i10(d // 3 + 1), i10(d % 3 + 1), i10(1), f10(model.forces[d])) for d in dofs]
    out.append("*END\n")
    path.write_text("".join(out), encoding="ascii")
    return path
