"""Tests of datagen.assets: built-in geometry, honest symmetries, models/ files, mesh loading, poses."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull, cKDTree
from scipy.spatial.distance import cdist

from datagen import layout
from datagen.assets import (
    BUILTIN_OBJECTS,
    ObjectModel,
    build_builtin,
    diameter_mm,
    finalize,
    load_mesh_file,
    model_from_mesh,
    models_info_entry,
    ply_bytes,
    sample_surface_points,
    stable_poses,
    write_models,
)
from datagen.assets import geometry as g
from datagen.assets.builtin import SEGMENTS
from eval.symmetry import symmetry_transforms

NAMES = sorted(BUILTIN_OBJECTS)


@pytest.fixture(scope="module")
def models():
    return {n: build_builtin(n) for n in NAMES}


def _surface_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    return trimesh.proximity.ProximityQuery(mesh).on_surface(points)[1]


# ------------------------------------------------------------------------------- geometry


# (size_x, size_y, size_z) ranges in mm: real objects' sizes (cup/teapot x includes the handle/spout)
SIZE_RANGES = {
    "cup": ((100, 120), (79, 81), (94, 96)),
    "teapot": ((190, 220), (135, 155), (135, 165)),
    "can": ((65.5, 66.5), (65.5, 66.5), (121.5, 122.5)),
    "fork": ((185, 195), (20, 30), (5, 15)),
    "knife": ((205, 215), (15, 25), (5, 12)),
    "bottle": ((69.5, 70.5), (69.5, 70.5), (249.5, 250.5)),
}


@pytest.mark.parametrize("name", NAMES)
def test_builtin_dimensions_and_face_counts(models, name):
    info = models_info_entry(models[name])
    for ax, (lo, hi) in zip("xyz", SIZE_RANGES[name]):
        assert lo <= info[f"size_{ax}"] <= hi, (name, ax, info[f"size_{ax}"])
    assert 2_000 <= len(models[name].mesh_mm.faces) <= 30_000


@pytest.mark.parametrize("name", NAMES)
def test_builtin_closed_outward_and_centred(models, name):
    mesh = models[name].mesh_mm
    solid = models[name].solid_mm()
    assert solid.is_watertight and solid.is_winding_consistent
    assert solid.volume > 0  # closed + positive volume = faces point outward
    assert np.all(mesh.area_faces > 1e-7)  # no degenerate faces
    lo, hi = mesh.bounds
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-5)
    # shading normals agree with the geometric normal of every face corner
    fn = mesh.face_normals
    vn = np.asarray(mesh.vertex_normals)[mesh.faces]
    assert np.all(np.einsum("fkc,fc->fk", vn, fn) > 0.2)
    np.testing.assert_allclose(np.linalg.norm(mesh.vertex_normals, axis=1), 1.0, atol=1e-6)


def test_builtin_physical_volumes(models):
    """Volumes of real objects: a 330/355 ml can encloses ~0.37 l; a fork is ~7 cm^3 of steel."""
    vol = {n: models[n].solid_mm().volume / 1000.0 for n in NAMES}  # cm^3
    assert 350 <= vol["can"] <= 400
    assert 4 <= vol["fork"] <= 12
    assert 100 <= vol["bottle"] <= 250  # glass only (the cavity is excluded)
    assert 80 <= vol["cup"] <= 200  # ceramic only


def _split_face(V, F, f):
    """Split face f = (a, b, c) at the midpoint m of edge a-b, leaving the zero-area cap (a, b, m)."""
    a, b, c = F[f]
    V = np.vstack([V, 0.5 * (V[a] + V[b])])
    m = len(V) - 1
    F = np.vstack([np.delete(F, f, axis=0), [(a, m, c), (m, b, c), (a, b, m)]])
    return V, F


def _degenerate_count(V, F):
    return int(np.sum(trimesh.Trimesh(V, F, process=False).area_faces < 1e-9))


def test_remove_degenerate_faces_flips_caps_and_collapses_needles():
    """Slivers as boolean back-ends leave them: the cleaned mesh is closed, outward and keeps its volume."""
    box = trimesh.creation.box((10.0, 20.0, 30.0))
    V, F = np.asarray(box.vertices, float), np.asarray(box.faces, np.int64)
    # a cap: three distinct collinear vertices, the mesh still closed
    Vc, Fc = _split_face(V, F, 0)
    assert _degenerate_count(Vc, Fc) == 1 and trimesh.Trimesh(Vc, Fc, process=False).is_watertight
    V2, F2 = g.remove_degenerate_faces(Vc, Fc)
    m2 = trimesh.Trimesh(V2, F2, process=False)
    assert _degenerate_count(V2, F2) == 0 and len(F2) == len(Fc)
    assert m2.is_watertight and m2.is_winding_consistent
    assert g.signed_volume(V2, F2) == pytest.approx(6000.0, rel=1e-12)
    # a needle: the midpoint vertex moved to within 1e-6 of a corner, two faces share the tiny edge
    a = Fc[-1, 0]
    Vn = Vc.copy()
    Vn[-1] = Vn[a] + 1e-6
    V3, F3 = g.remove_degenerate_faces(Vn, Fc)
    m3 = trimesh.Trimesh(V3, F3, process=False)
    assert _degenerate_count(V3, F3) == 0 and len(V3) == len(V) and len(F3) == len(F)
    assert m3.is_watertight and m3.is_winding_consistent
    assert g.signed_volume(V3, F3) == pytest.approx(6000.0, rel=1e-6)
    # an open mesh cannot be repaired this way: said, not silently broken
    a, b = Fc[-1, :2]
    neighbour = ((Fc == b) & (np.roll(Fc, -1, axis=1) == a)).any(1)
    with pytest.raises(ValueError, match="not closed"):
        g.remove_degenerate_faces(Vc, Fc[~neighbour])


def test_revolve_volume_matches_pappus():
    """A faceted body of revolution holds exactly N sin(2pi/N) / (2pi) of the smooth body's volume."""
    prof = np.array([(0, 0), (10, 0), (10, 5), (4, 12), (6, 20), (0, 20)], float)
    V, F = g.revolve(prof, 48)
    smooth = sum(
        np.pi * (z2 - z1) * (r1 * r1 + r1 * r2 + r2 * r2) / 3
        for (r1, z1), (r2, z2) in zip(prof[:-1], prof[1:])
    )
    expected = smooth * 48 * np.sin(2 * np.pi / 48) / (2 * np.pi)
    assert g.signed_volume(V, F) == pytest.approx(expected, rel=1e-12)
    with pytest.raises(ValueError, match="axis"):
        g.revolve(prof[1:], 48)


def test_crease_normals_split_cube_not_sphere():
    box = trimesh.creation.box((10, 20, 30))
    m = finalize(box.vertices, box.faces)
    assert len(m.vertices) == 24  # each corner split into 3 (one per face)
    n = np.asarray(m.vertex_normals)
    assert np.allclose(np.abs(n).max(axis=1), 1.0)  # axis-aligned normals
    sph = trimesh.creation.icosphere(subdivisions=3, radius=5.0)
    s = finalize(sph.vertices, sph.faces)
    assert len(s.vertices) == len(sph.vertices)  # nothing sharp: no split
    radial = s.vertices / np.linalg.norm(s.vertices, axis=1, keepdims=True)
    assert np.min(np.einsum("ij,ij->i", radial, s.vertex_normals)) > 0.999


def test_can_rim_and_knife_edge_are_split(models):
    """Sharp creases (the can's lid-panel edge, the knife's spine corners) get duplicated vertices."""
    for name in ("can", "knife"):
        mesh, solid = models[name].mesh_mm, models[name].solid_mm()
        assert len(mesh.vertices) > len(solid.vertices)
    can = models["can"].mesh_mm
    v, n = np.asarray(can.vertices), np.asarray(can.vertex_normals)
    top = v[:, 2].max()
    # the lid panel's rim ring (r = 24.4) carries both an up normal (panel) and a sideways one (wall)
    r = np.hypot(v[:, 0], v[:, 1])
    ring = (np.abs(r - 24.4) < 0.01) & (np.abs(v[:, 2] - (top - 122.0 + 116.6)) < 0.01)
    assert ring.sum() >= 2 * SEGMENTS
    assert n[ring, 2].max() > 0.999 and n[ring, 2].min() < 0.9


# ----------------------------------------------------------------------------- models_info


def test_diameter_exact_on_box_and_brute_force(models):
    box = trimesh.creation.box((10, 20, 30))
    m = ObjectModel("box", finalize(box.vertices, box.faces))
    assert models_info_entry(m)["diameter"] == pytest.approx(np.sqrt(10**2 + 20**2 + 30**2), rel=1e-12)
    for name in ("can", "knife"):
        v = np.asarray(models[name].mesh_mm.vertices)
        brute = max(cdist(v[i : i + 1500], v).max() for i in range(0, len(v), 1500))
        assert diameter_mm(v) == pytest.approx(brute, rel=1e-12)


@pytest.mark.parametrize("name", NAMES)
def test_models_info_bounds_and_symmetry_keys(models, name):
    model = models[name]
    info = models_info_entry(model)
    lo, hi = model.mesh_mm.bounds
    for k, ax in enumerate("xyz"):
        assert info[f"min_{ax}"] == pytest.approx(lo[k], abs=1e-9)
        assert info[f"size_{ax}"] == pytest.approx(hi[k] - lo[k], abs=1e-9)
    assert info["diameter"] >= np.linalg.norm(hi - lo) / np.sqrt(3)
    if name in ("can", "bottle"):
        assert info["symmetries_continuous"] == [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]
    else:
        assert "symmetries_continuous" not in info and "symmetries_discrete" not in info


# ------------------------------------------------------------------------------- symmetries


@pytest.mark.parametrize("name", NAMES)
def test_declared_symmetries_map_mesh_onto_itself(models, name):
    mesh = models[name].mesh_mm
    v = np.asarray(mesh.vertices)
    tree = cKDTree(v)
    # bop_toolkit's expansion, with the continuous step equal to the tessellation step
    sym_R, sym_t = symmetry_transforms(
        models[name].symmetries, max_sym_disc_step=np.pi / SEGMENTS * (1 + 1e-9)
    )
    assert np.allclose(sym_R[0], np.eye(3))
    # continuous symmetry discretised at the tessellation step, and discrete ones: vertices map to vertices
    for R, t in zip(sym_R[1:], sym_t[1:]):
        d, _ = tree.query(v @ R.T + t)
        assert d.max() <= 0.01, (name, d.max())
    if models[name].symmetries.get("symmetries_continuous"):
        # any angle: the surface moves by at most the facets' chord sag
        sub = v[np.random.default_rng(0).choice(len(v), 400, replace=False)]
        r_max = np.hypot(v[:, 0], v[:, 1]).max()
        sag = r_max * (1 - np.cos(np.pi / SEGMENTS))
        for deg in (17.0, 123.4, 251.0):
            R = trimesh.transformations.rotation_matrix(np.radians(deg), [0, 0, 1])[:3, :3]
            assert _surface_distance(mesh, sub @ R.T).max() <= sag + 1e-3


# proper rotations a symmetric-looking object might be (wrongly) given; none of these is a symmetry
CANDIDATES = {
    "cup": [("z", 90.0), ("z", 180.0)],
    "teapot": [("z", 90.0), ("z", 180.0)],
    "fork": [("x", 180.0), ("y", 180.0), ("z", 180.0)],
    "knife": [("x", 180.0), ("y", 180.0), ("z", 180.0)],
}


@pytest.mark.parametrize("name", sorted(CANDIDATES))
def test_undeclared_rotations_are_not_symmetries(models, name):
    mesh = models[name].mesh_mm
    v = np.asarray(mesh.vertices)
    sub = v[np.random.default_rng(1).choice(len(v), 600, replace=False)]
    for ax, deg in CANDIDATES[name]:
        R = trimesh.transformations.rotation_matrix(np.radians(deg), np.eye(3)["xyz".index(ax)])[:3, :3]
        assert _surface_distance(mesh, sub @ R.T).max() > 1.0, (name, ax, deg)


# ----------------------------------------------------------------------------- model files


def _materials(names):
    return {i + 1: {"type": "dielectric", "int_ior": 1.5, "tag": n} for i, n in enumerate(names)}


def test_write_models_roundtrip_and_deterministic(tmp_path, models):
    objs = {i + 1: models[n] for i, n in enumerate(NAMES)}
    mats = _materials(NAMES)
    write_models(tmp_path / "a", objs, mats)
    write_models(tmp_path / "b", {k: build_builtin(m.name) for k, m in objs.items()}, mats)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert [str(f) for f in files] == sorted(
        [f"models/obj_{i:06d}.ply" for i in objs] + ["models/models_info.json", "models/objects.json"]
    )
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    assert not [p for p in (tmp_path / "a").rglob(".*")]  # no temporaries left
    info = layout.read_models_info(tmp_path / "a")
    objects = layout.read_objects(tmp_path / "a")
    for obj_id, model in objs.items():
        back = trimesh.load(layout.model_path(tmp_path / "a", obj_id), process=False)
        np.testing.assert_array_equal(back.vertices, model.mesh_mm.vertices)  # float32-exact, mm
        np.testing.assert_array_equal(back.faces, model.mesh_mm.faces)
        np.testing.assert_allclose(back.vertex_normals, model.mesh_mm.vertex_normals, atol=1e-6)
        assert info[obj_id] == json.loads(json.dumps(models_info_entry(model)))
        assert objects[obj_id] == {
            "name": model.name,
            "material": mats[obj_id],
            "transparent": model.name == "bottle",
            "prior_eta": BUILTIN_OBJECTS[model.name].prior_eta,
        }
        # what readers see: models_info bounds equal the bounds of the stored vertices
        pts = layout.read_model_points_mm(tmp_path / "a", obj_id)
        assert info[obj_id]["min_x"] == pts[:, 0].min() and info[obj_id]["size_z"] == pytest.approx(
            np.ptp(pts[:, 2])
        )


def test_write_models_missing_material_writes_nothing(tmp_path, models):
    with pytest.raises(ValueError, match="material"):
        write_models(tmp_path, {1: models["can"], 2: models["cup"]}, {1: {"type": "conductor"}})
    assert not (tmp_path / "models").exists()


def test_ply_loads_in_mitsuba_with_normals(tmp_path, models):
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("llvm_ad_spectral_polarized")
    write_models(tmp_path, {5: models["knife"]}, {5: {"type": "conductor"}})
    shape = mi.load_dict({"type": "ply", "filename": str(layout.model_path(tmp_path, 5))})
    mesh = models["knife"].mesh_mm
    assert shape.vertex_count() == len(mesh.vertices) and shape.face_count() == len(mesh.faces)
    assert shape.has_vertex_normals()
    params = mi.traverse(shape)
    n = np.asarray(params["vertex_normals"]).reshape(-1, 3)
    np.testing.assert_allclose(n, mesh.vertex_normals, atol=1e-5)


def test_builtin_registry():
    assert set(BUILTIN_OBJECTS) == {"cup", "teapot", "can", "fork", "knife", "bottle"}
    etas = {n: d.prior_eta for n, d in BUILTIN_OBJECTS.items()}
    assert etas == {"knife": 2.75, "fork": 2.75, "bottle": 1.52, "cup": 1.5, "can": 1.35, "teapot": 1.54}
    assert [n for n, d in BUILTIN_OBJECTS.items() if d.transparent] == ["bottle"]
    assert {n: d.default_material for n, d in BUILTIN_OBJECTS.items()} == {
        "can": "polished_aluminium",
        "fork": "steel",
        "knife": "steel",
        "bottle": "glass",
        "cup": "ceramic",
        "teapot": "ceramic_glazed",
    }
    a, b = build_builtin("can"), build_builtin("can")
    a.mesh_mm.vertices[0] += 1.0  # a caller's edit must not leak into the next build
    a.symmetries["symmetries_continuous"].clear()
    assert not np.allclose(a.mesh_mm.vertices[0], b.mesh_mm.vertices[0])
    assert build_builtin("can").symmetries["symmetries_continuous"]
    with pytest.raises(ValueError, match="unknown built-in object 'spoon'"):
        build_builtin("spoon")


# ----------------------------------------------------------------------------- mesh loading


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".stl", ".glb"])
def test_load_mesh_file_units(tmp_path, suffix):
    box_m = trimesh.creation.box((0.1, 0.2, 0.3))
    box_m.apply_translation([0.5, 0.0, 0.0])
    path = tmp_path / f"box{suffix}"
    box_m.export(path)
    mm = load_mesh_file(path, "m")
    np.testing.assert_allclose(mm.extents, [100, 200, 300], rtol=1e-6)
    np.testing.assert_allclose(mm.bounds.mean(axis=0), [500, 0, 0], atol=1e-3)
    assert mm.is_watertight  # duplicated STL vertices are merged
    np.testing.assert_allclose(load_mesh_file(path, "cm").extents, [1, 2, 3], rtol=1e-6)


def test_load_mesh_file_concatenates_scene(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box((1, 1, 1)), node_name="a")
    scene.add_geometry(
        trimesh.creation.box((1, 1, 1)),
        node_name="b",
        transform=trimesh.transformations.translation_matrix([3, 0, 0]),
    )
    path = tmp_path / "two.glb"
    scene.export(path)
    mesh = load_mesh_file(path, "mm")
    np.testing.assert_allclose(mesh.bounds, [[-0.5, -0.5, -0.5], [3.5, 0.5, 0.5]], atol=1e-6)
    assert len(mesh.faces) == 24


def _glb(gltf: dict) -> bytes:
    """A binary glTF holding only a JSON chunk (a scene with nodes and no meshes)."""
    js = json.dumps(gltf).encode()
    js += b" " * (-len(js) % 4)
    chunk = len(js).to_bytes(4, "little") + b"JSON" + js
    return b"glTF" + (2).to_bytes(4, "little") + (12 + len(chunk)).to_bytes(4, "little") + chunk


def _bad_files(tmp_path):
    corrupt = tmp_path / "corrupt.ply"
    corrupt.write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\nend_header\n\x00\x01"
    )
    garbage = tmp_path / "garbage.stl"
    garbage.write_bytes(bytes(range(256)) * 3)
    empty = tmp_path / "points.obj"
    empty.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    nan = tmp_path / "nan.obj"
    nan.write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\n")
    noface_ply = tmp_path / "noface.ply"
    trimesh.PointCloud(np.eye(3)).export(noface_ply)
    empty_scene = tmp_path / "empty.glb"
    empty_scene.write_bytes(
        _glb({"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{}]})
    )
    wrong = tmp_path / "mesh.txt"
    wrong.write_text("hello")
    return [corrupt, garbage, empty, nan, noface_ply, empty_scene, wrong]


def test_load_mesh_file_errors_name_the_file(tmp_path):
    missing = tmp_path / "nope.ply"
    with pytest.raises(FileNotFoundError, match="nope.ply"):
        load_mesh_file(missing, "mm")
    for path in _bad_files(tmp_path):
        with pytest.raises(ValueError, match=path.name):
            load_mesh_file(path, "mm")
    box = tmp_path / "box.ply"
    trimesh.creation.box((1, 1, 1)).export(box)
    with pytest.raises(ValueError, match="unit"):
        load_mesh_file(box, "inch")


# ------------------------------------------------------------------------------ stable poses


def _check_stable(mesh, T, p):
    solid = g.welded(mesh)
    assert p.sum() == pytest.approx(1.0, abs=1e-12) and np.all(p > 0)
    assert np.all(np.diff(p) <= 1e-12)  # most probable first
    com = solid.center_mass
    v = np.asarray(solid.vertices)
    for Tk in T:
        R = Tk[:3, :3]
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) == pytest.approx(1.0)
        w = v @ R.T + Tk[:3, 3]
        assert abs(w[:, 2].min()) < 1e-9  # resting on z = 0
        # statically stable: the centre of mass lies over the contact polygon
        contact = w[w[:, 2] < 1e-6, :2]
        c = (R @ com + Tk[:3, 3])[:2]
        assert len(contact) >= 3
        h = ConvexHull(contact)
        assert np.all(h.equations[:, :2] @ c + h.equations[:, 2] <= 1e-6)


def test_stable_poses_box_closed_form():
    """A 10x20x30 box rests on each face; it lies on its largest faces most often."""
    box = trimesh.creation.box((10, 20, 30))
    T, p = stable_poses(box)
    assert len(T) == 6
    _check_stable(box, T, p)
    down = np.array([Tk[:3, :3].T @ [0, 0, -1] for Tk in T])  # the face normal touching the table
    heights = [Tk[2, 3] for Tk in T]
    assert np.allclose(np.abs(down).max(axis=1), 1.0)
    assert np.argmax(np.abs(down[0])) == 0 and heights[0] == pytest.approx(5.0)  # on a 20x30 face
    assert p[0] == pytest.approx(p[1]) and p[1] > p[2]


@pytest.mark.parametrize("name", ["knife", "can"])
def test_stable_poses_builtins(models, name):
    mesh = models[name].mesh_mm
    T, p = stable_poses(mesh)
    _check_stable(mesh, T, p)
    T2, p2 = stable_poses(build_builtin(name).mesh_mm)
    np.testing.assert_array_equal(T, T2)
    np.testing.assert_array_equal(p, p2)
    if name == "knife":  # lies flat: the long axis stays horizontal in every likely pose
        assert np.all(np.abs(T[p > 0.05][:, 2, 0]) < 0.2)


# ------------------------------------------------------------------------- surface sampling


def test_sample_surface_points_uniform_on_box():
    box = trimesh.creation.box((10, 20, 30))
    pts = sample_surface_points(box, 30_000, np.random.default_rng(3))
    again = sample_surface_points(box, 30_000, np.random.default_rng(3))
    np.testing.assert_array_equal(pts, again)
    assert _surface_distance(box, pts[:2000]).max() < 1e-9
    # share of points on the +-x, +-y, +-z faces is proportional to their area (600, 300, 200 of 1100)
    axis = np.argmax(np.abs(pts) / [5, 10, 15], axis=1)
    share = np.bincount(axis, minlength=3) / len(pts)
    np.testing.assert_allclose(share, np.array([600, 300, 200]) / 1100, atol=0.012)


def test_model_from_loaded_mesh_is_centred_oriented_and_creased(tmp_path):
    cyl = trimesh.creation.cylinder(radius=1.0, height=3.0, sections=64)  # cm
    cyl.apply_translation([5.0, 5.0, 5.0])
    cyl.invert()  # inward faces: must be turned outward
    path = tmp_path / "cyl.ply"
    cyl.export(path)
    model = model_from_mesh("cyl", load_mesh_file(path, "cm"), prior_eta=1.5)
    mesh = model.mesh_mm
    np.testing.assert_allclose(mesh.bounds, [[-10, -10, -15], [10, 10, 15]], atol=1e-5)
    assert model.solid_mm().volume > 0
    # the two rim edges are split (4 copies of each rim ring), the cap centres are not
    assert len(mesh.vertices) == 2 + 4 * 64
    n = np.asarray(mesh.vertex_normals)
    side = np.abs(n[:, 2]) < 1e-9
    np.testing.assert_allclose(np.linalg.norm(mesh.vertices[side, :2], axis=1), 10.0, rtol=1e-6)
    np.testing.assert_allclose(
        n[side, :2], mesh.vertices[side, :2] / 10.0, atol=1e-5
    )  # radial outward (float32 vertices)


def test_builtin_ply_bytes_identical_across_processes(models):
    """Fresh interpreters (other hash seeds, no cache) build byte-identical PLYs."""
    import hashlib
    import os
    import subprocess
    import sys

    code = (
        "import hashlib, sys; from datagen.assets import build_builtin as b, ply_bytes; "
        "print(' '.join(hashlib.sha256(ply_bytes(b(n).mesh_mm)).hexdigest() for n in sys.argv[1:]))"
    )
    env = dict(os.environ, PYTHONHASHSEED="12345")
    out = subprocess.run(
        [sys.executable, "-c", code, *NAMES], capture_output=True, text=True, env=env, check=True
    )
    here = [hashlib.sha256(ply_bytes(models[n].mesh_mm)).hexdigest() for n in NAMES]
    assert out.stdout.split() == here


def test_bottle_is_a_thick_walled_vessel_and_cup_is_hollow(models):
    """The bottle's inner surface is modelled: its cavity is outside the solid, its wall >= 3 mm."""
    bottle = models["bottle"].solid_mm()
    z0 = bottle.bounds[0][2]
    inside = bottle.contains([[0, 0, z0 + 125], [33.5, 0, z0 + 100], [0, 0, z0 + 6], [0, 0, z0 + 2]])
    assert inside.tolist() == [False, True, True, False]  # cavity, wall, base glass, punt
    mesh = models["bottle"].mesh_mm
    sel = np.random.default_rng(2).choice(len(mesh.vertices), 1500, replace=False)
    n = np.asarray(mesh.vertex_normals)[sel]
    origin = mesh.vertices[sel] - 1e-3 * n
    loc, idx, _ = mesh.ray.intersects_location(origin, -n, multiple_hits=False)
    wall = np.linalg.norm(loc - origin[idx], axis=1)
    assert len(idx) == len(sel) and wall.min() >= 2.95
    cup = models["cup"].solid_mm()
    axis_x = cup.bounds[0][0] + 40.0  # the body's axis (the handle sticks out towards +x)
    zc = cup.bounds[0][2]
    assert cup.contains([[axis_x, 0, zc + 50], [axis_x + 38, 0, zc + 50], [axis_x, 0, zc + 5]]).tolist() == [
        False,
        True,
        True,
    ]


def test_stable_poses_disk_cache_is_exact_and_survives_damage(tmp_path, monkeypatch):
    from datagen.assets import poses

    monkeypatch.setenv("POLAR6D_CACHE_DIR", str(tmp_path))
    box = trimesh.creation.box(extents=(30.0, 20.0, 10.0))
    poses._POSE_CACHE.clear()
    T0, p0 = stable_poses(box)
    files = list((tmp_path / "stable_poses").glob("*.npz"))
    assert len(files) == 1
    poses._POSE_CACHE.clear()  # a new process: the disk entry is used, bit for bit
    T1, p1 = stable_poses(box)
    assert np.array_equal(T0, T1) and np.array_equal(p0, p1)
    files[0].write_bytes(b"not an npz")  # damaged entry: recomputed, same result
    poses._POSE_CACHE.clear()
    T2, p2 = stable_poses(box)
    assert np.array_equal(T0, T2) and np.array_equal(p0, p2)
