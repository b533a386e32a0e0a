"""The fem stage's decks for other solvers, read back by readers that are not ctflow's.

FEBio (``.feb``): pyfebio's pydantic-xml models read the Mesh, MeshDomains,
MeshData, Material and LoadData sections (its Boundary and Loads models cannot
read a file back: they type 0/1 flags as ``Literal[0, 1]``, which text never
matches), and an XML check here holds every section to the rules that FEBio 4's
reader enforces. LS-DYNA (``.k``): lsdyna-mesh-reader reads nodes and solid
elements, dynakw reads parts, materials, node sets and curves, and the
fixed-width cards it does not know are read by their columns here. CalculiX
(``.inp``): meshio reads nodes and elements (ccx's own solve is in test_kernels_fem).
"""

from __future__ import annotations

import importlib
import os
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from ctflow.tasks.kernels.fem import calculix, febio, femodel, lsdyna, materials
from femtasks.meshes import box_mask, voxel_hexmesh

from ctflow import Workflow

T_PER_MM3 = femodel.G_PER_CM3_TO_T_PER_MM3
LOAD = {"fix": "zmin", "displace": {"set": "zmax", "axis": "z", "value": -0.01},
        "force": {"set": "xmax", "axis": "x", "value": 2.0}}


def two_sets_model() -> femodel.FEModel:
    """A 2 × 2 × 4 box of two element sets (label-1 below, label-2 above), displaced and pushed."""
    labels = np.ones((4, 2, 2), np.int32)
    labels[2:] = 2
    m = voxel_hexmesh(box_mask(2, 2, 4), spacing=0.5, labels=labels)
    cell_sets = {k: v[0] for k, v in m.cell_sets.items()}
    return femodel.build_model(m.points, m.cells[0].data, point_sets=m.point_sets, cell_sets=cell_sets,
                               materials={"default": {"E": 1000.0, "nu": 0.3},
                                          "label-2": {"E": 500.0, "nu": 0.25, "rho": 1.8}}, load=LOAD)


def density_model() -> femodel.FEModel:
    """A 3 × 3 × 3 box mapped from a grey volume that rises along x, y and z: 27 moduli, 27 densities."""
    m = voxel_hexmesh(box_mask(3, 3, 3))
    z, y, x = np.mgrid[:3, :3, :3].astype(float)
    grey = x + 3 * y + 9 * z
    pts, cells = m.points, m.cells[0].data
    _, rho, E = materials.map_density(grey, pts, cells, spacing=(1, 1, 1), origin=(0.5, 0.5, 0.5),
                                      calibration=[[0.0, 0.2], [26.0, 1.5]], a=6850.0, b=1.49, bins=256)
    return femodel.build_model(pts, cells, point_sets=m.point_sets, cell_sets={}, materials={}, load=LOAD,
                               element_modulus=E, element_density=rho, density_nu=0.3)


def _reader(module: str):
    """A reader of the dev extra: skipped where it is not installed, required in CI."""
    try:
        return importlib.import_module(module)
    except ImportError:
        message = f"{module} is not installed (pip install -e .[dev])"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"required in CI: {message}")
        pytest.skip(message)


# ---------------------------------------------------------------- FEBio


def check_feb_rules(root: ET.Element) -> dict:
    """Hold a .feb file to FEBio 4's reader rules; return what it defines (ids, sets, maps)."""
    assert root.tag == "febio_spec" and root.attrib == {"version": "4.0"}
    known = ["Module", "Globals", "Control", "Material", "Mesh", "MeshDomains", "MeshData", "Boundary", "Loads",
             "LoadData", "Output"]
    tags = [s.tag for s in root]
    assert tags[0] == "Module" and len(set(tags)) == len(tags) and set(tags) <= set(known), tags
    assert root.find("Module").attrib == {"type": "solid"}
    assert root.findtext("Control/analysis") == "STATIC"
    mats = root.findall("Material/material")
    assert [int(m.get("id")) for m in mats] == list(range(1, len(mats) + 1))  # id = count + 1
    names = [m.get("name") for m in mats]
    assert all(names) and len(set(names)) == len(names)  # a domain finds its material by name
    node_ids = [int(n.get("id")) for n in root.iter("node") if n.get("id") is not None]
    assert np.all(np.diff(node_ids) > 0)  # strictly increasing through the file
    for n in root.find("Mesh/Nodes"):
        assert len(n.text.split(",")) == 3
    blocks = root.findall("Mesh/Elements")
    elem_sets = {}
    for b in blocks:
        assert b.get("name") and b.get("type") == "hex8"
        ids = [int(e.get("id")) for e in b]
        assert np.all(np.diff(ids) > 0)  # increasing within a block
        conn = np.array([[int(v) for v in e.text.split(",")] for e in b])
        assert conn.shape[1] == 8 and conn.min() >= 1 and set(conn.ravel()) <= set(node_ids)
        elem_sets[b.get("name")] = ids
    all_ids = [i for ids in elem_sets.values() for i in ids]
    assert len(set(all_ids)) == len(all_ids) and len(elem_sets) == len(blocks)
    node_sets = {}
    for s in root.findall("Mesh/NodeSet"):
        assert len(s) == 0 and s.get("name") not in node_sets  # a leaf: ids as text
        node_sets[s.get("name")] = [int(v) for v in s.text.split(",")]
        assert set(node_sets[s.get("name")]) <= set(node_ids)
    domains = root.findall("MeshDomains/SolidDomain")
    assert sorted(d.get("name") for d in domains) == sorted(elem_sets)
    assert {d.get("mat") for d in domains} <= set(names)
    maps = {}
    for d in root.findall("MeshData/ElementData"):
        assert set(d.attrib) <= {"name", "elem_set", "type", "data_type", "format"}  # 4.0 stops on others
        assert d.get("elem_set") in elem_sets and d.get("data_type", "scalar") == "scalar"
        lids = [int(e.get("lid")) for e in d]
        assert lids == list(range(1, len(elem_sets[d.get("elem_set")]) + 1))  # lid: place in the set
        maps[d.get("name")] = (d.get("elem_set"), np.array([float(e.text) for e in d]))
    for d in root.findall("MeshData/NodeData"):
        assert set(d.attrib) <= {"name", "node_set", "type", "data_type"} and d.get("node_set") in node_sets
        assert [int(e.get("lid")) for e in d] == list(range(1, len(node_sets[d.get("node_set")]) + 1))
        maps[d.get("name")] = (d.get("node_set"), np.array([float(e.text) for e in d]))
    for m in mats:
        assert m.get("type") in febio.MATERIALS and {p.tag for p in m} == {"E", "v", "density"}
        for p in m:
            if p.get("type") == "map":
                dom = next(d.get("name") for d in domains if d.get("mat") == m.get("name"))
                assert maps[p.text][0] == dom  # the map covers the material's domain
    lcs = root.findall("LoadData/load_controller")
    assert [int(c.get("id")) for c in lcs] == list(range(1, len(lcs) + 1))
    assert all(c.get("type") == "loadcurve" for c in lcs)
    for bc in root.findall("Boundary/bc"):
        assert bc.get("node_set") in node_sets
        if bc.get("type") == "zero displacement":
            assert {p.tag: p.text for p in bc}.keys() == {"x_dof", "y_dof", "z_dof"}
            assert {p.text for p in bc} <= {"0", "1"}
        else:
            assert bc.get("type") == "prescribed displacement" and bc.findtext("dof") in ("x", "y", "z")
            assert 1 <= int(bc.find("value").get("lc")) <= len(lcs)
    for load in root.findall("Loads/nodal_load"):
        assert load.get("type") == "nodal_load" and load.get("node_set") in node_sets
        scale = load.find("scale")
        assert 1 <= int(scale.get("lc")) <= len(lcs) and maps[scale.text][0] == load.get("node_set")
    return {"elem_sets": elem_sets, "node_sets": node_sets, "maps": maps}


def read_feb(path) -> dict:
    """Nodes, elements, node sets and each element's E, ν, ρ, read by pyfebio's section models."""
    _reader("pyfebio")
    from pyfebio import loaddata, material, mesh, meshdata, meshdomains

    root = ET.parse(path).getroot()
    defined = check_feb_rules(root)
    feb_mesh = mesh.Mesh.from_xml(ET.tostring(root.find("Mesh")))
    doms = meshdomains.MeshDomains.from_xml(ET.tostring(root.find("MeshDomains")))
    data = meshdata.MeshData.from_xml(ET.tostring(root.find("MeshData")))
    mats = material.Material.from_xml(ET.tostring(root.find("Material")))
    curves = loaddata.LoadData.from_xml(ET.tostring(root.find("LoadData")))
    assert [c.points.points for c in curves.load_controllers] == [["0,0", "1,1"]]
    points = np.array([[float(v) for v in n.text.split(",")] for n in feb_mesh.nodes[0].all_nodes])
    maps = {d.name: np.array([e.text for e in d.all_elements], float) for d in data.element_data}
    by_name = {m.name: m for m in mats.all_materials}
    n_elems = sum(len(b.all_elements) for b in feb_mesh.elements)
    cells = np.zeros((n_elems, 8), int)
    props = np.full((n_elems, 3), np.nan)
    for block in feb_mesh.elements:
        ids = np.array([e.id for e in block.all_elements]) - 1
        cells[ids] = [[int(v) - 1 for v in e.text.split(",")] for e in block.all_elements]
        mat = by_name[next(d.mat for d in doms.solid_domains if d.name == block.name)]
        for col, param in enumerate((mat.E, mat.v, mat.density)):
            props[ids, col] = maps[param.text] if param.type == "map" else float(param.text)
    sets = {s.name: np.array([int(v) - 1 for v in s.text.split(",")]) for s in feb_mesh.node_sets}
    return {"points": points, "cells": cells, "E": props[:, 0], "nu": props[:, 1],
            "rho": props[:, 2] / T_PER_MM3, "sets": sets, "root": root, **defined}


def read_feb_xml(path) -> dict:
    """The same reading as :func:`read_feb` through the standard library's XML parser alone, after the
    format's rule check: pyfebio's pydantic-xml models take minutes on a model of thousands of elements."""
    root = ET.parse(path).getroot()
    defined = check_feb_rules(root)
    nodes = root.find("Mesh/Nodes")
    points = np.array([[float(v) for v in n.text.split(",")] for n in nodes])
    maps = {name: values for name, (_, values) in defined["maps"].items()}
    mats = {m.get("name"): m for m in root.findall("Material/material")}
    domain_mat = {d.get("name"): d.get("mat") for d in root.findall("MeshDomains/SolidDomain")}
    blocks = root.findall("Mesh/Elements")
    n_elems = sum(len(b) for b in blocks)
    cells = np.zeros((n_elems, 8), int)
    props = np.full((n_elems, 3), np.nan)
    for b in blocks:
        ids = np.array([int(e.get("id")) for e in b]) - 1
        cells[ids] = [[int(v) - 1 for v in e.text.split(",")] for e in b]
        mat = mats[domain_mat[b.get("name")]]
        for col, tag in enumerate(("E", "v", "density")):
            p = mat.find(tag)
            props[ids, col] = maps[p.text] if p.get("type") == "map" else float(p.text)
    return {"points": points, "cells": cells, "E": props[:, 0], "nu": props[:, 1],
            "rho": props[:, 2] / T_PER_MM3, "root": root, **defined}


def _hex_volumes_febio(points, cells):
    """Element volumes with FEBio's hex8 shape functions: node k at FEBio's (r, s, t) corner k."""
    rst = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                    [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], float)
    dN = rst / 8.0  # dN_k/d(r, s, t) at the element centre
    J = np.einsum("cki,kj->cij", points[cells], dN)
    return 8.0 * np.linalg.det(J)


@pytest.mark.parametrize("make,mapped", [(two_sets_model, False), (density_model, True)])
def test_feb_reads_back_nodes_elements_sets_and_every_modulus(tmp_path, make, mapped):
    model = make()
    out = read_feb(febio.write_feb(model, tmp_path / "m.feb"))
    np.testing.assert_array_equal(out["points"], model.points)  # written with repr: exact
    np.testing.assert_array_equal(out["cells"], model.cells)  # FEBio's hex8 order is VTK's
    assert np.all(_hex_volumes_febio(out["points"], out["cells"]) > 0)
    np.testing.assert_array_equal(out["E"], model.E)
    np.testing.assert_array_equal(out["nu"], model.nu)
    np.testing.assert_allclose(out["rho"], model.rho, rtol=1e-14)
    for name, nodes in model.node_sets.items():
        np.testing.assert_array_equal(out["sets"][name], nodes)
    assert bool(out["root"].findall("MeshData/ElementData")) == mapped
    n_materials = len(np.unique(np.stack([model.E, model.nu, model.rho], 1), axis=0))
    assert len(out["elem_sets"]) == (1 if mapped else n_materials)
    if mapped:
        assert len(np.unique(model.E)) == len(model.E) == 27  # every element its own modulus
    # loads: the nodal forces per node, through the NodeData map; the displacement at lc 1
    (load,) = out["root"].findall("Loads/nodal_load")
    nodes = out["sets"][load.get("node_set")]
    forces = np.zeros_like(model.forces)
    forces[3 * nodes + "xyz".index(load.findtext("dof"))] = out["maps"][load.find("scale").text][1]
    np.testing.assert_array_equal(forces, model.forces)
    assert forces.sum() == pytest.approx(2.0)
    bcs = {bc.get("type"): bc for bc in out["root"].findall("Boundary/bc")}
    assert bcs["zero displacement"].get("node_set") == "zmin"
    assert float(bcs["prescribed displacement"].findtext("value")) == -0.01


def _unnamed_material(root):
    del root.find("Material/material").attrib["name"]


def _node_set_with_children(root):
    ET.SubElement(root.find("Mesh/NodeSet"), "n", id="1")


def _map_with_other_attribute(root):
    root.find("MeshData/ElementData").set("var", "E")


def _ids_out_of_order(root):
    block = root.find("Mesh/Elements")
    first, second = block[0].get("id"), block[1].get("id")
    block[0].set("id", second)
    block[1].set("id", first)


@pytest.mark.parametrize("break_rule", [_unnamed_material, _node_set_with_children, _map_with_other_attribute,
                                        _ids_out_of_order])
def test_the_feb_rule_check_catches_what_febio_refuses(tmp_path, break_rule):
    root = ET.parse(febio.write_feb(density_model(), tmp_path / "m.feb")).getroot()
    check_feb_rules(root)
    break_rule(root)
    with pytest.raises(AssertionError):
        check_feb_rules(root)


def test_feb_material_and_analysis_are_checked(tmp_path):
    model = two_sets_model()
    text = febio.write_feb(model, tmp_path / "n.feb", material="neo-Hookean").read_text(encoding="latin-1")
    assert text.count('type="neo-Hookean"') == 2
    with pytest.raises(femodel.FEModelError, match="pick one of isotropic elastic, neo-Hookean"):
        febio.write_feb(model, tmp_path / "x.feb", material="linear")
    with pytest.raises(femodel.FEModelError, match="analysis 'modal' is not written"):
        febio.write_feb(model, tmp_path / "x.feb", analysis="modal")


# ---------------------------------------------------------------- LS-DYNA


def _keyword_blocks(text: str) -> list[tuple[str, list[str]]]:
    blocks = []
    for line in text.splitlines():
        if line.startswith("*"):
            blocks.append((line.strip(), []))
        elif not line.startswith("$"):
            blocks[-1][1].append(line)
    return blocks


def _columns(line: str, width: int, n: int) -> list[str]:
    return [line[i * width:(i + 1) * width].strip() for i in range(n)]


def read_k(path) -> dict:
    """Nodes and elements (lsdyna-mesh-reader), parts, materials and sets (dynakw), the rest by column."""
    lsdyna_mesh_reader = _reader("lsdyna_mesh_reader")
    dynakw = _reader("dynakw")

    deck = lsdyna_mesh_reader.Deck(str(path))
    (nodes,) = deck.node_sections
    (solids,) = deck.element_solid_sections
    order = np.argsort(nodes.nid)
    points = nodes.coordinates[order]
    index = np.empty(nodes.nid.max() + 1, int)
    index[nodes.nid] = np.arange(len(nodes.nid))
    conn = index[np.asarray(solids.node_ids).reshape(-1, 8)]  # ids -> 0-based
    eorder = np.argsort(solids.eid)
    cells, pid = conn[eorder], np.asarray(solids.pid)[eorder]
    parts, mats, sets = {}, {}, {}
    kinds = dynakw.KeywordType
    for kw in dynakw.DynaKeywordReader(str(path)).keywords():
        if kw.type == kinds.PART:
            card = kw.cards["Card 2"]
            for p, m in zip(card["PID"], card["MID"], strict=True):
                parts[int(p)] = int(m)
        elif kw.type == kinds.MAT_ELASTIC:
            c = kw.cards["Card 1"]
            mats[int(c["MID"][0])] = (float(c["E"][0]), float(c["PR"][0]), float(c["RO"][0]))
        elif kw.type == kinds.SET_NODE:
            ids = np.stack([kw.cards["Card 2"][f"NID{k}"] for k in range(1, 9)], 1).ravel()
            sets[int(kw.cards["Card 1"]["SID"][0])] = (kw.title, np.sort(ids[ids > 0]) - 1)
    return {"points": points, "cells": cells, "pid": pid, "parts": parts, "mats": mats, "sets": sets,
            "text": path.read_text()}


@pytest.mark.parametrize("make", [two_sets_model, density_model])
def test_k_reads_back_nodes_elements_parts_and_materials(tmp_path, make):
    model = make()
    path = lsdyna.write_k(model, tmp_path / "m.k")
    out = read_k(path)
    np.testing.assert_allclose(out["points"], model.points, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(out["cells"], model.cells)  # LS-DYNA's hexahedron order is VTK's
    # every element's part's *MAT_ELASTIC: E, nu, rho (t/mm³) to the 10 columns' precision
    props = np.array([out["mats"][out["parts"][p]] for p in out["pid"]])
    np.testing.assert_allclose(props[:, 0], model.E, rtol=1e-6)
    np.testing.assert_allclose(props[:, 1], model.nu, rtol=1e-6)
    np.testing.assert_allclose(props[:, 2], model.rho * T_PER_MM3, rtol=1e-5)
    n_groups = len(np.unique(np.stack([model.E, model.nu, model.rho], 1), axis=0))
    assert len(out["parts"]) == len(out["mats"]) == n_groups  # one part per (E, nu, rho)
    sets = {title: nodes for title, nodes in out["sets"].values()}
    for name, nodes in model.node_sets.items():
        np.testing.assert_array_equal(sets[name], nodes)
    # our own read of the cards, by their columns (and no line past 80 columns)
    blocks = _keyword_blocks(out["text"])
    assert blocks[0][0] == "*KEYWORD" and blocks[-1][0] == "*END"
    assert all(len(line) <= 80 for _, lines in blocks for line in lines)
    cards = dict(blocks)
    assert _columns(cards["*CONTROL_IMPLICIT_GENERAL"][0], 10, 2) == ["1", "1."]
    assert _columns(cards["*CONTROL_IMPLICIT_SOLUTION"][0], 10, 1) == ["1"]
    assert _columns(cards["*SECTION_SOLID"][0], 10, 2) == ["1", "2"]
    for (kw, lines), (_, next_lines) in zip(blocks, blocks[1:], strict=False):
        if kw == "*PART":
            pid, secid, mid = (int(v) for v in _columns(lines[1], 10, 3))
            assert next_lines and secid == 1 and parts_match(next_lines[0], mid, out["mats"])
    sid = {title: s for s, (title, _) in out["sets"].items()}
    spc = [_columns(lines[0], 10, 5) for kw, lines in blocks if kw == "*BOUNDARY_SPC_SET"]
    assert spc == [[str(sid["zmin"]), "0", "1", "1", "1"]]
    motion = [_columns(lines[0], 10, 5) for kw, lines in blocks if kw == "*BOUNDARY_PRESCRIBED_MOTION_SET"]
    assert motion == [[str(sid["zmax"]), "3", "2", "1", "-0.01"]]
    loads = np.array([[float(v) for v in _columns(line, 10, 4)] for line in cards["*LOAD_NODE_POINT"]])
    forces = np.zeros_like(model.forces)
    forces[3 * (loads[:, 0].astype(int) - 1) + loads[:, 1].astype(int) - 1] = loads[:, 3]
    np.testing.assert_allclose(forces, model.forces, rtol=1e-6)


def parts_match(line: str, mid: int, mats: dict) -> bool:
    """A *MAT_ELASTIC card read by its columns equals dynakw's reading of the same material."""
    m, ro, e, pr = _columns(line, 10, 4)
    return int(m) == mid and (float(e), float(pr), float(ro)) == mats[mid]


def test_k_fixed_fields_hold_their_width():
    assert lsdyna.fixed_float(17000.0, 10) == "    17000."
    assert lsdyna.fixed_float(1.23456789e-9, 10) == "1.23457e-9"
    assert len(lsdyna.fixed_float(-123.456789012345, 16)) == 16
    for x in (6850.0 * 1.37 ** 1.49, -1e-300, 3.0e21, 0.1 + 0.2):
        for w in (10, 16, 20):
            s = lsdyna.fixed_float(x, w)
            assert len(s) == w and float(s) == pytest.approx(x, rel=10.0 ** (6 - w))
    with pytest.raises(femodel.FEModelError, match="does not fit 8 columns"):
        lsdyna.fixed_int(123456789, 8)
    with pytest.raises(femodel.FEModelError, match="elform 3: pick one of 2"):
        lsdyna.write_k(two_sets_model(), "unused.k", elform=3)


# ---------------------------------------------------------------- CalculiX


@pytest.mark.parametrize("element", ["C3D8", "C3D8I"])
def test_inp_reads_back_in_meshio_with_the_element_asked_for(tmp_path, element):
    import meshio

    model = two_sets_model()
    path = calculix.write_deck(model, tmp_path / "m.inp", element=element)
    text = path.read_text()
    assert f"*ELEMENT, TYPE={element}, ELSET=EALL" in text and f"linear elastic {element} model" in text
    assert text.count("*MATERIAL") == 2  # elements of equal (E, nu, rho) share a material
    m = meshio.read(path, file_format="abaqus")
    np.testing.assert_allclose(m.points, model.points, rtol=1e-12)
    np.testing.assert_array_equal(m.cells_dict["hexahedron"], model.cells)
    with pytest.raises(femodel.FEModelError, match="pick one of C3D8, C3D8I"):
        calculix.write_deck(model, tmp_path / "x.inp", element="C3D8R")


def test_c3d8i_frees_a_cantilever_of_shear_locking_in_ccx(tmp_path, require):
    """A 2 × 2 × 20 cantilever (ν = 0), tip force P: Timoshenko's PL³/3EI + PL/κGA."""
    require(calculix.ccx_path() is not None, calculix.NOT_FOUND)
    m = voxel_hexmesh(box_mask(2, 2, 20))
    E, P, L, h = 1000.0, 0.1, 20.0, 2.0
    model = femodel.build_model(m.points, m.cells[0].data, point_sets=m.point_sets, cell_sets={},
                                materials={"default": {"E": E, "nu": 0.0}},
                                load={"fix": "zmin", "force": {"set": "zmax", "axis": "x", "value": P}})
    expected = P * L ** 3 / (3 * E * h ** 4 / 12) + P * L / (5 / 6 * E / 2 * h * h)
    tip = {}
    for element in ("C3D8", "C3D8I"):
        (tmp_path / element).mkdir()
        out = calculix.run_ccx(calculix.write_deck(model, tmp_path / element / "fem.inp", element=element))
        tip[element] = out.displacement[m.point_sets["zmax"], 0].mean()
    assert tip["C3D8I"] == pytest.approx(expected, rel=0.005)  # measured: 0.9984
    assert tip["C3D8"] / expected < 0.9  # full integration locks: 0.888


# ---------------------------------------------------------------- the stage and the CLI

WORKFLOW = """\
[workflow]
name = "decks"
store = ".ctflow"

[stages.ct]
task = "femvolume"
shape = [6, 3, 3]
low = 0.0
high = 5.0

[stages.mesh]
task = "femmesh"
inputs = { volume = "ct" }
shape = "box"
size = [3, 3, 6]

[stages.fe]
task = "fem"
input = "mesh"

[stages.fe.materials.density]
volume = "ct"
a = 6850.0
b = 1.49
calibration = [[0.0, 0.3], [5.0, 1.2]]
bins = 256

[stages.fe.load]
fix = "zmin"
displace = { set = "zmax", axis = "z", value = -0.01 }
"""


def test_stage_keeps_decks_and_the_cli_exports_them(tmp_path, cli):
    (tmp_path / "workflow.toml").write_text(textwrap.dedent(WORKFLOW))
    wf = Workflow.load(tmp_path / "workflow.toml")
    res = wf.run(scheduler="sync")
    assert res.ok, res.stages["fe"].error
    E_cell = wf.artifact("fe").cell_data["youngs_modulus"][0]  # meshes/result.vtu
    assert len(np.unique(E_cell)) == 6  # one modulus per layer of the grey-value ramp
    for ext in (".feb", ".k"):
        proc = cli("export", tmp_path / "workflow.toml", "fe", "-o", tmp_path / f"model{ext}", cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
    feb = read_feb(tmp_path / "model.feb")
    np.testing.assert_array_equal(feb["E"], E_cell)
    k = read_k(tmp_path / "model.k")
    np.testing.assert_allclose([k["mats"][k["parts"][p]][0] for p in k["pid"]], E_cell, rtol=1e-6)
    np.testing.assert_array_equal(k["cells"], feb["cells"])
    (wf.artifact_path("fe") / "febio" / "fem.feb").unlink()
    proc = cli("export", tmp_path / "workflow.toml", "fe", "-o", tmp_path / "again.feb", cwd=tmp_path)
    assert proc.returncode != 0 and "keeps no FEBio model" in proc.stderr


SHIPPED = Path(__file__).parents[2] / "workflows"


@pytest.mark.parametrize("name", ["quick.toml", "real-i13.toml"])
def test_shipped_workflows_decks_round_trip(tmp_path, cli, name):
    """The shipped workflows as they are (their store moved to a temporary folder), solved, then exported as
    .feb, .k and .inp through the CLI: every deck, read by a reader that is not ctflow's, holds the result
    mesh's nodes and elements and every element's modulus."""
    import meshio

    path = tmp_path / name
    text = (SHIPPED / name).read_text().replace('store = ".ctflow"', f'store = "{tmp_path / "store"}"')
    path.write_text(text.replace('"../data/', f'"{SHIPPED.parent / "data"}/'))
    proc = cli("run", path, cwd=tmp_path)  # a fresh process, as a user runs it (pymeshlab included)
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = Workflow.load(path).artifact("fe")
    E_cell = result.cell_data["youngs_modulus"][0]
    for ext in (".feb", ".k", ".inp"):
        proc = cli("export", path, "fe", "-o", tmp_path / f"model{ext}", cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
    feb = read_feb_xml(tmp_path / "model.feb")
    np.testing.assert_allclose(feb["points"], result.points, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(feb["cells"], result.cells[0].data)
    np.testing.assert_array_equal(feb["E"], E_cell)
    k = read_k(tmp_path / "model.k")
    np.testing.assert_allclose(k["points"], result.points, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(k["cells"], result.cells[0].data)
    np.testing.assert_allclose([k["mats"][k["parts"][p]][0] for p in k["pid"]], E_cell, rtol=1e-6)
    inp = meshio.read(tmp_path / "model.inp", file_format="abaqus")
    np.testing.assert_allclose(inp.points, result.points, rtol=1e-11, atol=1e-12)
    np.testing.assert_array_equal(inp.cells[0].data, result.cells[0].data)
    np.testing.assert_allclose(inp_moduli(tmp_path / "model.inp", len(E_cell)), E_cell, rtol=1e-9)


def inp_moduli(path, n_elements: int) -> np.ndarray:
    """Each element's E from an Abaqus deck's *ELSET, *SOLID SECTION and *MATERIAL/*ELASTIC cards."""
    elsets: dict[str, list[int]] = {}
    moduli: dict[str, float] = {}
    sections: dict[str, str] = {}
    current, material, expect_elastic = None, None, False
    for line in Path(path).read_text().splitlines():
        upper = line.strip().upper()
        if upper.startswith("*"):
            opts = dict(o.split("=", 1) for o in (x.strip() for x in upper.split(",")[1:]) if "=" in o)
            current = opts.get("ELSET") if upper.startswith("*ELSET") else None
            if upper.startswith("*MATERIAL"):
                material = opts["NAME"]
            if upper.startswith("*SOLID SECTION"):
                sections[opts["ELSET"]] = opts["MATERIAL"]
            expect_elastic = upper.startswith("*ELASTIC")
            continue
        if current is not None and upper:
            elsets.setdefault(current, []).extend(int(v) - 1 for v in upper.split(",") if v.strip())
        elif expect_elastic and upper:
            moduli[material] = float(upper.split(",")[0])
            expect_elastic = False
    E = np.full(n_elements, np.nan)
    for elset, mat in sections.items():
        E[elsets[elset]] = moduli[mat]
    assert not np.isnan(E).any(), "an element has no section"
    return E
