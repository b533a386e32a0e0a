"""FEBio: write a model as an FEBio 4.0 input file (``.feb``).

The file is XML, built with :mod:`xml.etree.ElementTree`. Sections, in order:
``Module`` (solid), ``Control`` (one static step, time 1), ``Material``, ``Mesh``,
``MeshDomains``, ``MeshData``, ``Boundary``, ``Loads``, ``LoadData`` and ``Output``.
The rules that FEBio 4's reader enforces, and that this writer keeps:

- node ids increase strictly through the file; element ids increase within each
  ``Elements`` block, whose ``name`` is required and becomes an element set;
- materials are numbered ``id`` 1, 2, ... in order, with unique names, and a
  ``SolidDomain`` finds its material by ``mat=NAME``, not by number;
- a ``NodeSet`` is a leaf: a comma-separated id list, no child tags;
- an ``ElementData`` map has only the attributes ``name``, ``elem_set``,
  ``data_type`` (and ``type``, ``format``); its ``lid`` is the 1-based position
  within the element set; a parameter uses it as ``<E type="map">NAME</E>``;
- format 4.0 stops on unknown attributes; ``lc="n"`` is only allowed on
  load-curve-driven parameters (``value`` of a prescribed displacement,
  ``scale`` of a nodal load).

FEBio's ``hex8`` node order is VTK's (nodes 1-4 the bottom face counter-clockwise
seen from the top, 5-8 above them: FEBio's ``FEHex8`` shape functions have
node 1 at (-1, -1, -1), 2 at (+1, -1, -1), 3 at (+1, +1, -1), 4 at (-1, +1, -1)),
so cells are written as they are. Units: mm, N, MPa and t/mm³ (densities are
converted from g/cm³). Elements of equal (E, ν, ρ) share one domain and one
material, as in the CalculiX deck; a model with more distinct materials than
``max_materials`` (a CT density mapping) gets one domain and material per
Poisson ratio, whose ``E`` and ``density`` are element maps.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Literal

import numpy as np

from . import materials
from .femodel import G_PER_CM3_TO_T_PER_MM3, FEModel, FEModelError

MATERIALS = ("isotropic elastic", "neo-Hookean")
MAX_MATERIALS = 16
DOFS = "xyz"


def _num(x: float) -> str:
    """The shortest text that reads back as the same double."""
    return repr(float(x))


def _ids(ids: np.ndarray) -> str:
    return ",".join(str(int(i)) for i in np.asarray(ids).ravel())


def _sub(parent: ET.Element, tag: str, text: str | None = None, **attrib: str) -> ET.Element:
    el = ET.SubElement(parent, tag, {k: str(v) for k, v in attrib.items()})
    if text is not None:
        el.text = text
    return el


def material_groups(model: FEModel, *, max_materials: int = MAX_MATERIALS) -> tuple[np.ndarray, np.ndarray, bool]:
    """Group elements into domains: ((C,) domain index, (D, 3) their (E, ν, ρ), mapped).

    Elements of equal (E, ν, ρ) share a domain; when that gives more than
    ``max_materials`` domains, elements are grouped by ν alone (``mapped``: E and
    ρ then vary within a domain, and the returned E, ρ are NaN).
    """
    group, uniq = materials.material_groups(model.E, model.nu, model.rho)
    if len(uniq) <= max_materials:
        return group, uniq, False
    nus, group = np.unique(model.nu, return_inverse=True)
    uniq = np.stack([np.full(len(nus), np.nan), nus, np.full(len(nus), np.nan)], axis=1)
    return group.ravel(), uniq, True


def write_feb(model: FEModel, path: str | Path, *, analysis: str = "static",
              material: Literal["isotropic elastic", "neo-Hookean"] = "isotropic elastic",
              max_materials: int = MAX_MATERIALS) -> Path:
    """Write ``model`` as an FEBio 4.0 ``.feb`` file: one static step, time 0 to 1.

    Parameters
    ----------
    model : the model (nodes in mm, (C, 8) VTK hexahedra, moduli in MPa, forces in N)
    path : the ``.feb`` file to write
    analysis : ``"static"`` (the only one written)
    material : FEBio's material type for every domain, ``"isotropic elastic"``
        (St Venant-Kirchhoff, linear at small strain) or ``"neo-Hookean"``
    max_materials : above this many distinct (E, ν, ρ), E and ρ are element maps

    Returns
    -------
    path

    Examples
    --------
    >>> import tempfile
    >>> from ctflow.tasks.kernels.fem.femodel import build_model
    >>> pts = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], float)
    >>> model = build_model(pts, np.array([[0, 1, 3, 2, 4, 5, 7, 6]]), point_sets={"bottom": [0, 1, 2, 3],
    ...     "top": [4, 5, 6, 7]}, cell_sets={}, materials={"default": {"E": 100.0}},
    ...     load={"fix": "bottom", "displace": {"set": "top", "axis": "z", "value": -0.01}})
    >>> out = write_feb(model, Path(tempfile.mkdtemp()) / "m.feb")
    >>> ET.parse(out).getroot().attrib
    {'version': '4.0'}
    """
    if analysis != "static":
        raise FEModelError(f"FEBio deck: analysis {analysis!r} is not written; only 'static' is")
    if material not in MATERIALS:
        raise FEModelError(f"FEBio deck: material {material!r}: pick one of {', '.join(MATERIALS)}")
    path = Path(path)
    group, props, mapped = material_groups(model, max_materials=max_materials)
    domains = [f"Part{k + 1}" for k in range(len(props))]
    members = [np.flatnonzero(group == k) for k in range(len(props))]
    force_sets = _force_sets(model)
    root = ET.Element("febio_spec", version="4.0")
    _sub(root, "Module", type="solid")
    _control(root)
    _materials(root, props, domains, material=material, mapped=mapped)
    _mesh(root, model, domains, members, force_sets)
    doms = _sub(root, "MeshDomains")
    for k, name in enumerate(domains):
        _sub(doms, "SolidDomain", name=name, mat=f"MAT{k + 1}")
    _mesh_data(root, model, domains, members, force_sets, mapped=mapped)
    _boundary_and_loads(root, model, force_sets)
    out = _sub(root, "Output")
    plot = _sub(out, "plotfile", type="febio")
    for var in ("displacement", "stress", "reaction forces"):
        _sub(plot, "var", type=var)
    if model.loaded_set is not None:
        log = _sub(out, "logfile")
        _sub(log, "node_data", data="Rx;Ry;Rz", delim=",", node_set=model.loaded_set)
    ET.indent(root, space=" ")
    ET.ElementTree(root).write(path, encoding="ISO-8859-1", xml_declaration=True)
    return path


def _materials(root: ET.Element, props: np.ndarray, domains: list[str], *, material: str, mapped: bool) -> None:
    mats = _sub(root, "Material")
    for k, (E, nu, rho) in enumerate(props):
        mat = _sub(mats, "material", id=k + 1, name=f"MAT{k + 1}", type=material)
        if mapped:
            _sub(mat, "density", f"density_{domains[k]}", type="map")
            _sub(mat, "E", f"E_{domains[k]}", type="map")
        else:
            _sub(mat, "density", _num(rho * G_PER_CM3_TO_T_PER_MM3))
            _sub(mat, "E", _num(E))
        _sub(mat, "v", _num(nu))


def _mesh(root: ET.Element, model: FEModel, domains: list[str], members: list[np.ndarray],
          force_sets: dict) -> None:
    mesh = _sub(root, "Mesh")
    nodes = _sub(mesh, "Nodes")
    for i, (x, y, z) in enumerate(np.asarray(model.points, float).tolist()):
        ET.SubElement(nodes, "node", id=str(i + 1)).text = f"{x!r},{y!r},{z!r}"
    conn = (np.asarray(model.cells) + 1).tolist()
    for name, elems in zip(domains, members, strict=True):
        block = _sub(mesh, "Elements", type="hex8", name=name)
        for e in elems.tolist():
            ET.SubElement(block, "elem", id=str(e + 1)).text = ",".join(map(str, conn[e]))
    sets = dict(model.node_sets)
    sets.update({name: loaded for name, (_, loaded, _) in force_sets.items()})
    for name, ids in sets.items():
        _sub(mesh, "NodeSet", _ids(np.asarray(ids) + 1), name=name)


def _mesh_data(root: ET.Element, model: FEModel, domains: list[str], members: list[np.ndarray],
               force_sets: dict, *, mapped: bool) -> None:
    data = _sub(root, "MeshData")
    if mapped:
        for name, elems in zip(domains, members, strict=True):
            for field, values in (("density", model.rho[elems] * G_PER_CM3_TO_T_PER_MM3), ("E", model.E[elems])):
                emap = _sub(data, "ElementData", name=f"{field}_{name}", elem_set=name, data_type="scalar")
                for lid, v in enumerate(values.tolist()):
                    ET.SubElement(emap, "elem", lid=str(lid + 1)).text = repr(v)
    for name, (_, _, values) in force_sets.items():
        nmap = _sub(data, "NodeData", name=f"{name}_value", node_set=name, data_type="scalar")
        for lid, v in enumerate(values):
            _sub(nmap, "node", _num(v), lid=lid + 1)


def _boundary_and_loads(root: ET.Element, model: FEModel, force_sets: dict) -> None:
    bcs = _sub(root, "Boundary")
    for i, (name, axes, value) in enumerate(model.constraints):
        if value == 0.0:
            bc = _sub(bcs, "bc", name=f"fix{i + 1}_{name}", node_set=name, type="zero displacement")
            for a in range(3):
                _sub(bc, f"{DOFS[a]}_dof", "1" if a in axes else "0")
            continue
        for a in axes:
            bc = _sub(bcs, "bc", name=f"displace{i + 1}_{name}_{DOFS[a]}", node_set=name,
                      type="prescribed displacement")
            _sub(bc, "dof", DOFS[a])
            _sub(bc, "value", _num(value), lc="1")
            _sub(bc, "relative", "0")
    loads = _sub(root, "Loads")
    for name, (axis, _, _) in force_sets.items():
        load = _sub(loads, "nodal_load", name=name, node_set=name, type="nodal_load")
        _sub(load, "relative", "0")
        _sub(load, "dof", DOFS[axis])
        _sub(load, "scale", f"{name}_value", lc="1", type="map")
    lc = _sub(_sub(root, "LoadData"), "load_controller", id=1, name="LC1", type="loadcurve")
    _sub(lc, "interpolate", "LINEAR")
    _sub(lc, "extend", "CONSTANT")
    pts = _sub(lc, "points")
    _sub(pts, "pt", "0,0")
    _sub(pts, "pt", "1,1")


def _control(root: ET.Element) -> None:
    control = _sub(root, "Control")
    _sub(control, "analysis", "STATIC")
    _sub(control, "time_steps", "1")
    _sub(control, "step_size", "1")
    stepper = _sub(control, "time_stepper", type="default")
    _sub(stepper, "max_retries", "5")
    _sub(stepper, "opt_iter", "10")
    _sub(stepper, "dtmin", "0.01")
    _sub(stepper, "dtmax", "1")
    solver = _sub(control, "solver", type="solid")
    _sub(solver, "dtol", "0.001")
    _sub(solver, "etol", "0.01")
    _sub(solver, "rtol", "0")
    _sub(solver, "qn_method", type="BFGS")


def _force_sets(model: FEModel) -> dict[str, tuple[int, np.ndarray, np.ndarray]]:
    """Nodal forces by axis: name -> (axis, (k,) nodes, (k,) N), the nodes that carry a force."""
    taken = set(model.node_sets)
    out = {}
    forces = np.asarray(model.forces).reshape(-1, 3)
    for a in range(3):
        nodes = np.flatnonzero(forces[:, a])
        if nodes.size:
            name = f"nodal_force_{DOFS[a]}"
            while name in taken:
                name = "_" + name
            out[name] = (a, nodes, forces[nodes, a])
    return out
