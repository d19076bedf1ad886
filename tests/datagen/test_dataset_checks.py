"""Checks on a generated dataset, read from the files only (what a consumer sees).

Layout exactly as docs/conventions.md, "Dataset layout"; sha256s in dataset.json; NOCS -> model
coordinates -> pose -> K lands on its own pixel and on the model surface; depth is the z of that
point; normals are the mesh's interpolated vertex normals there; masks agree with gt_info; models
are in mm with the bounds of models_info; AoLP agrees with the GT normals on opaque objects.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull
from scipy.spatial.distance import pdist

from datagen import layout
from polarimetry import aolp, dolp, inverse_model
from polarimetry.io import read_png, read_stokes_exr, read_vector_exr

from .generate_fixtures import shared_dataset, tiny_config


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return shared_dataset(tmp_path_factory)[1]


def _frames(root: Path):
    man = layout.read_json(root / layout.MANIFEST)
    return [(f["split"], f["scene_id"], f["im_id"]) for f in man["frames"] if f["status"] == "ok"]


def _mesh(root: Path, obj_id: int) -> trimesh.Trimesh:
    return trimesh.load(root / f"models/obj_{obj_id:06d}.ply", process=False, force="mesh")


def _visible_points(root: Path, split: str, scene: int, im: int):
    """Per visible instance: (gt, pixel coords (M, 2) u v, p_obj_mm (M, 3) from NOCS, p_cam_mm (M, 3))."""
    d = root / split / f"{scene:06d}"
    gts = layout.read_json(d / "scene_gt.json")[str(im)]
    nocs = read_vector_exr(d / f"nocs/{im:06d}.exr")
    info = layout.read_json(root / "models/models_info.json")
    out = []
    for gt_id, gt in enumerate(gts):
        m = read_png(d / f"mask_visib/{im:06d}_{gt_id:06d}.png") == 255
        if not m.any():
            continue
        mi = info[str(gt["obj_id"])]
        lo = np.array([mi["min_x"], mi["min_y"], mi["min_z"]])
        size = np.array([mi["size_x"], mi["size_y"], mi["size_z"]])
        v, u = np.nonzero(m)
        p_obj = lo + nocs[v, u].astype(np.float64) * size
        R = np.reshape(gt["cam_R_m2c"], (3, 3))
        p_cam = p_obj @ R.T + np.asarray(gt["cam_t_m2c"])
        out.append((gt, np.stack([u, v], 1), p_obj, p_cam))
    return out


def test_layout_exactly_as_documented(dataset):
    root = dataset
    man = layout.read_json(root / "dataset.json")
    expected = {"dataset.json", "camera.json", "models/models_info.json", "models/objects.json"}
    expected |= {f"models/obj_{int(k):06d}.ply" for k in layout.read_json(root / "models/objects.json")}
    for split, scene, im in _frames(root):
        s = f"{split}/{scene:06d}"
        expected |= {f"{s}/scene_camera.json", f"{s}/scene_gt.json", f"{s}/scene_gt_info.json"}
        expected |= {f"{s}/rgb/{im:06d}.png", f"{s}/pol/{im:06d}.exr", f"{s}/raw/{im:06d}.png"}
        expected |= {f"{s}/depth/{im:06d}.png", f"{s}/normal/{im:06d}.exr", f"{s}/nocs/{im:06d}.exr"}
        for g in range(len(layout.read_json(root / s / "scene_gt.json")[str(im)])):
            expected |= {f"{s}/mask/{im:06d}_{g:06d}.png", f"{s}/mask_visib/{im:06d}_{g:06d}.png"}
    visible = {
        p.relative_to(root).as_posix()
        for p in root.rglob("*")
        if p.is_file() and not any(part.startswith(".") for part in p.relative_to(root).parts)
    }
    assert visible == expected
    assert len(man["frames"]) == 4
    bop_cam = layout.read_json(root / "camera.json")
    assert set(bop_cam) == {"cx", "cy", "fx", "fy", "width", "height", "depth_scale"}


def test_manifest_sha256(dataset):
    root = dataset
    man = layout.read_json(root / "dataset.json")
    listed = dict(man["files"])
    for f in man["frames"]:
        listed.update(f["files"])
    for rel, digest in listed.items():
        assert hashlib.sha256((root / rel).read_bytes()).hexdigest() == digest, rel
    on_disk = {
        p.relative_to(root).as_posix()
        for p in root.rglob("*")
        if p.is_file() and not any(part.startswith(".") for part in p.relative_to(root).parts)
    }
    assert on_disk - set(listed) == {"dataset.json"}  # every file but the manifest itself is hashed


def test_nocs_pose_projection_surface_depth(dataset):
    root = dataset
    n_checked = 0
    for split, scene, im in _frames(root):
        d = root / split / f"{scene:06d}"
        cam = layout.read_json(d / "scene_camera.json")[str(im)]
        K = np.reshape(cam["cam_K"], (3, 3))
        depth_mm = read_png(d / f"depth/{im:06d}.png").astype(np.float64) * cam["depth_scale"]
        for gt, uv, p_obj, p_cam in _visible_points(root, split, scene, im):
            proj = p_cam @ K.T
            proj = proj[:, :2] / proj[:, 2:3]
            assert np.abs(proj - uv).max() <= 0.5, "NOCS point does not project onto its pixel"
            _, dist, _ = trimesh.proximity.closest_point(_mesh(root, gt["obj_id"]), p_obj)
            assert dist.max() <= 0.5, f"NOCS point {dist.max():.3f} mm off the model surface"
            z_png = depth_mm[uv[:, 1], uv[:, 0]]
            assert np.abs(z_png - p_cam[:, 2]).max() <= 0.5
            n_checked += len(uv)
    assert n_checked > 200


def test_normals_are_mesh_shading_normals(dataset):
    root = dataset
    errs = []
    for split, scene, im in _frames(root):
        d = root / split / f"{scene:06d}"
        cam = layout.read_json(d / "scene_camera.json")[str(im)]
        K = np.reshape(cam["cam_K"], (3, 3))
        n_img = read_vector_exr(d / f"normal/{im:06d}.exr").astype(np.float64)
        for gt, uv, p_obj, _ in _visible_points(root, split, scene, im):
            mesh = _mesh(root, gt["obj_id"])
            closest, _, tri = trimesh.proximity.closest_point(mesh, p_obj)
            bary = trimesh.triangles.points_to_barycentric(mesh.triangles[tri], closest)
            vn = np.asarray(mesh.vertex_normals)[mesh.faces[tri]]  # (M, 3, 3)
            n_obj = (bary[:, :, None] * vn).sum(1)
            n_cam = n_obj @ np.reshape(gt["cam_R_m2c"], (3, 3)).T
            n_cam /= np.linalg.norm(n_cam, axis=1, keepdims=True)
            rays = np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(K).T
            n_cam *= np.where((n_cam * rays).sum(1) > 0, -1.0, 1.0)[:, None]  # facing the camera
            stored = n_img[uv[:, 1], uv[:, 0]]
            assert np.allclose(np.linalg.norm(stored, axis=1), 1.0, atol=1e-4)
            assert np.all((stored * rays).sum(1) < 0)  # stored normals face the camera
            errs.append(np.degrees(np.arccos(np.clip((stored * n_cam).sum(1), -1, 1))))
    errs = np.concatenate(errs)
    assert np.median(errs) < 0.5
    assert np.mean(errs < 2.0) > 0.95  # crease-split vertices: the nearest triangle may be the neighbour


def test_masks_match_gt_info(dataset):
    root = dataset
    for split, scene, im in _frames(root):
        d = root / split / f"{scene:06d}"
        gts = layout.read_json(d / "scene_gt.json")[str(im)]
        infos = layout.read_json(d / "scene_gt_info.json")[str(im)]
        depth = read_png(d / f"depth/{im:06d}.png")
        nocs = read_vector_exr(d / f"nocs/{im:06d}.exr")
        union = np.zeros(depth.shape, bool)
        assert len(gts) == len(infos) >= 1
        for g, info in enumerate(infos):
            m = read_png(d / f"mask/{im:06d}_{g:06d}.png")
            mv = read_png(d / f"mask_visib/{im:06d}_{g:06d}.png")
            assert m.dtype == mv.dtype == np.uint8 and set(np.unique(m)) | set(np.unique(mv)) <= {0, 255}
            m, mv = m == 255, mv == 255
            assert not (mv & ~m).any() and not (mv & union).any()
            union |= mv
            assert info["px_count_visib"] == mv.sum()
            assert info["px_count_valid"] == (m & (depth > 0)).sum()
            touches = m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any()
            assert info["px_count_all"] == m.sum() if not touches else info["px_count_all"] >= m.sum()
            assert info["visib_fract"] == pytest.approx(mv.sum() / max(info["px_count_all"], 1))
            if mv.any():
                v, u = np.nonzero(mv)
                assert info["bbox_visib"] == [u.min(), v.min(), u.max() - u.min(), v.max() - v.min()]
                v, u = np.nonzero(m)
                x, y, w, h = info["bbox_obj"]
                assert x <= u.min() and y <= v.min() and x + w >= u.max() and y + h >= v.max()
                if not touches:
                    assert info["bbox_obj"] == [u.min(), v.min(), u.max() - u.min(), v.max() - v.min()]
        assert not np.any(nocs[~union])  # NOCS only on visible objects


def test_models_in_mm_match_models_info(dataset):
    root = dataset
    info = layout.read_json(root / "models/models_info.json")
    objects = layout.read_json(root / "models/objects.json")
    assert set(info) == set(objects) == {"1", "2"}
    for k, mi in info.items():
        mesh = _mesh(root, int(k))
        v = np.asarray(mesh.vertices)
        lo, hi = v.min(0), v.max(0)
        np.testing.assert_allclose([mi["min_x"], mi["min_y"], mi["min_z"]], lo, atol=1e-3)
        np.testing.assert_allclose([mi["size_x"], mi["size_y"], mi["size_z"]], hi - lo, atol=1e-3)
        hull = v[ConvexHull(v).vertices]
        assert mi["diameter"] == pytest.approx(pdist(hull).max(), abs=1e-3)
        assert 40.0 < mi["diameter"] < 400.0  # a cup / a can in millimetres
        assert np.asarray(mesh.vertex_normals).shape == v.shape


@pytest.mark.slow
def test_aolp_agrees_with_normals_on_opaque_objects(tmp_path):
    """The >= 85 % rule from the stored files: AoLP vs the GT normals' predicted AoLP (ray frames).

    Glazed ceramics (pplastic): AoLP must match the diffuse or the specular prediction, within 10 deg
    (20 deg where DoLP < 0.15), on visible pixels with DoLP > 0.05. The same numbers, computed by the
    generator's own check (datagen.render.validate_render) from the in-memory render, are in
    dataset.json: both must agree.
    """
    from datagen.runner import generate

    cfg = tiny_config(
        tmp_path,
        objects=[{"obj_id": 1, "name": "cup"}, {"obj_id": 2, "name": "teapot"}],
        dataset={"name": "aolp", "seed": 3, "splits": {"train": {"scenes": 2, "frames_per_scene": 2}}},
        camera={"resize": [64, 56], "distance": [0.3, 0.4]},
        render={"spp": 32, "max_depth": 8},
    )
    root = tmp_path / "ds"
    generate(cfg, root, validate="all", progress=False)
    objects = layout.read_json(root / "models/objects.json")
    man = {(f["scene_id"], f["im_id"]): f for f in layout.read_json(root / "dataset.json")["frames"]}
    agree = checked = 0
    for split, scene, im in _frames(root):
        d = root / split / f"{scene:06d}"
        K = np.reshape(layout.read_json(d / "scene_camera.json")[str(im)]["cam_K"], (3, 3))
        S = read_stokes_exr(d / f"pol/{im:06d}.exr").astype(np.float64)[:3].sum(-1)
        n = read_vector_exr(d / f"normal/{im:06d}.exr").astype(np.float64)
        rho, phi = dolp(S, 0), aolp(S, 0)
        for g, gt in enumerate(layout.read_json(d / "scene_gt.json")[str(im)]):
            obj = objects[str(gt["obj_id"])]
            assert obj["material"]["type"] == "pplastic" and not obj["transparent"]
            mv = read_png(d / f"mask_visib/{im:06d}_{g:06d}.png") == 255
            inv, valid = inverse_model(n, obj["prior_eta"], K, return_valid=True)
            m = mv & valid & (rho > 0.05)
            err_s = np.abs(((phi - inv.aolp_s) + math.pi / 2) % math.pi - math.pi / 2)
            err_d = np.abs(((phi - inv.aolp_d) + math.pi / 2) % math.pi - math.pi / 2)
            ok = (np.minimum(err_s, err_d) <= np.radians(np.where(rho < 0.15, 20.0, 10.0))) & m
            agree += int(ok.sum())
            checked += int(m.sum())
            theirs = man[(scene, im)]["validation"]["per_instance"].get(str(g))
            if m.any():
                assert theirs["checked_px"] == m.sum()
                assert theirs["agree_fraction"] == pytest.approx(ok.sum() / m.sum(), abs=1e-9)
    assert checked > 500
    assert agree / checked >= 0.85, f"AoLP agreement {agree / checked:.3f} on {checked} px"
