"""datagen.render: camera conventions, exact ground truth, determinism and input errors."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import trimesh

from datagen.mitsuba_scene import require_variant, scene_dict
from datagen.render import pixel_rays_cam, render_frame, render_stokes_only
from datagen.spec import InstanceSpec, LightingSpec, RenderSpec
from polarimetry.spectral import stokes_srgb_to_camera

from .render_scenes import (
    BLACK_PPLASTIC_15,
    box_ply,
    frame_spec,
    intrinsics,
    look_at_cv,
    plane_shape,
    pose,
    rot,
    sphere_ply,
)

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")

W, H = 64, 48
GREY = {"type": "pplastic", "diffuse_reflectance": {"type": "rgb", "value": 0.5}, "alpha": 0.1}


def _write_models_info(folder: Path, entries: dict[int, trimesh.Trimesh]) -> None:
    info = {}
    for obj_id, mesh in entries.items():
        mn, mx = mesh.bounds
        info[str(obj_id)] = {
            "min_x": mn[0], "min_y": mn[1], "min_z": mn[2],
            "size_x": mx[0] - mn[0], "size_y": mx[1] - mn[1], "size_z": mx[2] - mn[2],
        }  # fmt: skip
    (folder / "models_info.json").write_text(
        json.dumps({k: {a: float(b) for a, b in v.items()} for k, v in info.items()})
    )


def _scene(tmp: Path, *, with_info: bool = True, spp: int = 4):
    """A box in front of (and partly hiding) a sphere, on a support plane; off-centre principal point."""
    models = tmp / "models"
    models.mkdir(exist_ok=True)
    sph, box = sphere_ply(models, name="obj_000001.ply"), box_ply(models, name="obj_000002.ply")
    if with_info:
        _write_models_info(models, {1: trimesh.load(sph, process=False), 2: trimesh.load(box, process=False)})
    T_sph = pose(rot([0, 0, 1], 0.4) @ rot([1, 0, 0], 0.3), [0.0, 0.05, 0.04])
    T_box = pose(rot([0, 0, 1], 0.7), [0.02, -0.06, 0.05])
    inst = [
        InstanceSpec(obj_id=1, mesh_path=str(sph), T_world_obj=T_sph, bsdf=GREY),
        InstanceSpec(obj_id=2, mesh_path=str(box), T_world_obj=T_box, bsdf=BLACK_PPLASTIC_15),
    ]
    T_wc = look_at_cv([0.05, -0.35, 0.15], [0.0, 0.02, 0.03])
    K = intrinsics(W, H, 50.0, dcx=3.7, dcy=-2.2)
    return frame_spec(inst, T_wc, K, W, H, shapes=[plane_shape(0.0, 0.6)], spp=spp)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("gt")
    spec = _scene(tmp)
    return spec, render_frame(spec)


def test_sensor_rays_are_the_k_rays_at_pixel_centres(tmp_path):
    import mitsuba as mi

    spec = _scene(tmp_path)
    require_variant(spec.render.variant)
    sensor = mi.load_dict(scene_dict(spec)["sensor"])
    v, u = np.mgrid[0:H, 0:W]
    film = mi.Point2f(((u.ravel() + 0.5) / W).astype(np.float32), ((v.ravel() + 0.5) / H).astype(np.float32))
    ray, _ = sensor.sample_ray(0.0, 0.5, film, mi.Point2f(0.5, 0.5))
    T_wc = spec.camera.T_world_cam
    d_cam = np.array(ray.d, dtype=np.float64).reshape(3, -1).T @ T_wc[:3, :3]
    p = d_cam @ spec.camera.K.T
    px = p[:, :2] / p[:, 2:]
    np.testing.assert_allclose(px, np.stack([u.ravel(), v.ravel()], 1), atol=1e-3)
    np.testing.assert_allclose(d_cam, pixel_rays_cam(spec.camera.K, W, H), atol=1e-6)
    o = np.array(ray.o, dtype=np.float64).reshape(3, -1).T
    assert (
        np.abs(np.cross(o - T_wc[:3, 3], d_cam @ T_wc[:3, :3].T)).max() < 1e-6
    )  # rays leave the camera centre


def test_gt_normals_and_hits_equal_mitsubas_own_surface_interaction(tmp_path):
    """The numpy interpolation from preliminary hits = Mitsuba's full ray_intersect (second method)."""
    import mitsuba as mi

    from datagen.render import _load, ground_truth

    spec = _scene(tmp_path)
    scene = _load(spec)
    gt = ground_truth(scene, spec)
    T_wc = spec.camera.T_world_cam
    d_w = pixel_rays_cam(spec.camera.K, W, H) @ T_wc[:3, :3].T
    o = [np.full(W * H, c, dtype=np.float32) for c in T_wc[:3, 3]]
    si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*o), mi.Vector3f(*d_w.T.astype(np.float32))))
    on = gt["visib_index"].ravel() >= 0
    n_w = np.array(si.sh_frame.n, dtype=np.float64).reshape(3, -1).T
    n_w *= -np.sign((np.array(si.n, dtype=np.float64).reshape(3, -1).T * d_w).sum(1, keepdims=True))
    np.testing.assert_allclose(gt["normals_cam"].reshape(-1, 3)[on], (n_w @ T_wc[:3, :3])[on], atol=1e-5)
    z = (np.array(si.p, dtype=np.float64).reshape(3, -1).T - T_wc[:3, 3]) @ T_wc[:3, 2]
    valid = np.array(si.is_valid(), dtype=bool)
    np.testing.assert_array_equal(valid, gt["depth_m"].ravel() > 0)
    np.testing.assert_allclose(gt["depth_m"].ravel()[valid], z[valid], atol=1e-6)


def _hits(spec, r, i):
    """Camera-frame points of instance i's visible pixels from NOCS, and their pixels."""
    info = json.loads((Path(spec.instances[i].mesh_path).parent / "models_info.json").read_text())[
        str(spec.instances[i].obj_id)
    ]
    mn = np.array([info["min_x"], info["min_y"], info["min_z"]])
    size = np.array([info["size_x"], info["size_y"], info["size_z"]])
    vv, uu = np.nonzero(r.visib_index == i)
    p_obj_mm = mn + r.nocs[vv, uu].astype(np.float64) * size
    T = r.T_cam_obj[i]
    p_cam = p_obj_mm * 1e-3 @ T[:3, :3].T + T[:3, 3]
    return p_obj_mm, p_cam, uu, vv


def test_gt_nocs_pose_depth_and_projection_agree(rendered):
    spec, r = rendered
    K = spec.camera.K
    assert r.T_cam_obj.shape == (2, 4, 4)
    for i in range(2):
        p_obj_mm, p_cam, uu, vv = _hits(spec, r, i)
        assert len(uu) > 50
        proj = p_cam @ K.T
        px = proj[:, :2] / proj[:, 2:]
        assert np.abs(px - np.stack([uu, vv], 1)).max() <= 0.5  # lands on its own pixel
        assert np.abs(px - np.stack([uu, vv], 1)).max() <= 0.01  # (in fact at its centre)
        mesh = trimesh.load(spec.instances[i].mesh_path, process=False)
        _, dist, _ = trimesh.proximity.closest_point(mesh, p_obj_mm)
        assert dist.max() <= 0.5, dist.max()  # on the model's surface (mm)
        assert np.abs(r.depth_m[vv, uu] - p_cam[:, 2]).max() * 1e3 <= 0.5
        assert np.all((r.nocs[vv, uu] >= 0) & (r.nocs[vv, uu] <= 1))


def test_gt_normals_are_the_interpolated_vertex_normals(rendered):
    spec, r = rendered
    for i in range(2):
        p_obj_mm, _, uu, vv = _hits(spec, r, i)
        mesh = trimesh.load(spec.instances[i].mesh_path, process=False)
        closest, _, tri = trimesh.proximity.closest_point(mesh, p_obj_mm)
        bary = trimesh.triangles.points_to_barycentric(mesh.triangles[tri], closest)
        n_obj = (mesh.vertex_normals[mesh.faces[tri]] * bary[..., None]).sum(1)
        n_cam = n_obj @ r.T_cam_obj[i][:3, :3].T
        n_cam /= np.linalg.norm(n_cam, axis=1, keepdims=True)
        d = pixel_rays_cam(spec.camera.K, W, H).reshape(H, W, 3)[vv, uu]
        f_cam = mesh.face_normals[tri] @ r.T_cam_obj[i][:3, :3].T
        n_cam *= -np.sign((f_cam * d).sum(1, keepdims=True))  # flipped where the back face was hit
        n_gt = r.normals_cam[vv, uu].astype(np.float64)
        ang = np.degrees(np.arccos(np.clip((n_gt * n_cam).sum(1), -1, 1)))
        assert np.percentile(ang, 99) <= 1.0 and np.median(ang) < 0.1, (np.median(ang), ang.max())
        np.testing.assert_allclose(np.linalg.norm(n_gt, axis=1), 1.0, atol=1e-5)
    facing = (r.normals_cam * pixel_rays_cam(spec.camera.K, W, H).reshape(H, W, 3)).sum(-1)
    on = r.visib_index >= 0
    assert np.mean(facing[on] < 0) > 0.99
    assert np.all(r.normals_cam[~on] == 0) and np.all(r.nocs[~on] == 0)


def test_support_and_background_depth(rendered):
    spec, r = rendered
    T_wc = spec.camera.T_world_cam
    d_w = pixel_rays_cam(spec.camera.K, W, H) @ T_wc[:3, :3].T
    t_plane = -T_wc[2, 3] / d_w[:, 2]  # ray hits the z = 0 plane
    p = T_wc[:3, 3] + t_plane[:, None] * d_w
    on_plane = (t_plane > 0) & (np.abs(p[:, 0]) < 0.6) & (np.abs(p[:, 1]) < 0.6)
    z_plane = (t_plane * pixel_rays_cam(spec.camera.K, W, H)[:, 2]).reshape(H, W)
    support = on_plane.reshape(H, W) & (r.visib_index < 0)
    assert support.sum() > 100
    np.testing.assert_allclose(r.depth_m[support], z_plane[support], atol=5e-4)
    miss = ~on_plane.reshape(H, W) & (r.visib_index < 0)
    assert miss.sum() > 10 and np.all(r.depth_m[miss] == 0)


def test_amodal_masks_equal_each_instance_rendered_alone(rendered):
    spec, r = rendered
    vis = [r.visib_index == i for i in range(2)]
    for i in range(2):
        assert np.all(r.amodal_masks[i][vis[i]])  # visible subset of amodal
    assert r.amodal_masks[0].sum() > vis[0].sum() + 20  # the box hides part of the sphere
    for i in range(2):  # a second method: the instance alone in the scene, its visible mask
        alone = replace(spec, instances=[spec.instances[i]], shapes=[], render=replace(spec.render, spp=1))
        np.testing.assert_array_equal(render_frame(alone).visib_index == 0, r.amodal_masks[i])


def test_nocs_box_comes_from_models_info_else_ply_bounds(tmp_path):
    a = tmp_path / "a"
    a.mkdir()
    b = tmp_path / "b"
    b.mkdir()
    with_info = render_frame(_scene(a, with_info=True, spp=1))
    without = render_frame(_scene(b, with_info=False, spp=1))
    np.testing.assert_allclose(with_info.nocs, without.nocs, atol=1e-6)
    # a different box in models_info.json is the one used
    info_path = a / "models" / "models_info.json"
    info = json.loads(info_path.read_text())
    info["1"]["min_x"] -= 10.0
    info["1"]["size_x"] *= 2.0
    info_path.write_text(json.dumps(info))
    moved = render_frame(_scene(a, with_info=False, spp=1))
    m = with_info.visib_index == 0
    x_mm = with_info.nocs[m, 0] * (info["1"]["size_x"] / 2.0) + info["1"]["min_x"] + 10.0
    np.testing.assert_allclose(moved.nocs[m, 0], (x_mm - info["1"]["min_x"]) / info["1"]["size_x"], atol=1e-5)


def test_one_and_two_threads_are_bitwise_identical_and_seed_matters(tmp_path):
    spec = _scene(tmp_path, spp=8)
    r1, r2 = render_frame(spec, threads=1), render_frame(spec, threads=2)
    for name in ("stokes", "visib_index", "amodal_masks", "depth_m", "normals_cam", "nocs", "T_cam_obj"):
        a, b = getattr(r1, name), getattr(r2, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    other = render_frame(replace(spec, render=replace(spec.render, seed=spec.render.seed + 1)))
    assert not np.array_equal(other.stokes, r1.stokes)
    np.testing.assert_array_equal(other.visib_index, r1.visib_index)


def test_stored_colour_is_camera_rgb_of_the_bare_render(tmp_path):
    spec = _scene(tmp_path, spp=4)
    bare = render_stokes_only(spec)  # Mitsuba's channels: R G B S0.R .. S3.B, sRGB, y-up basis
    assert bare.shape == (H, W, 15)
    srgb = render_frame(spec, camera="srgb").stokes
    S_bare = (
        bare[..., 3:].reshape(H, W, 4, 3).transpose(2, 0, 1, 3)
        * np.array([1, 1, -1, -1])[:, None, None, None]
    )
    np.testing.assert_array_equal(srgb, S_bare.astype(np.float32))
    np.testing.assert_allclose(bare[..., :3], bare[..., 3:6], rtol=1e-5, atol=1e-6)  # R, G, B = S0
    cam = render_frame(spec)
    assert cam.extras["colour_space"] == "Nikon 5100 (NPL)"
    np.testing.assert_allclose(
        cam.stokes, stokes_srgb_to_camera(srgb.astype(np.float64)), rtol=1e-6, atol=1e-7
    )
    assert set(cam.extras["timing_s"]) == {"load", "render", "gt"}


def test_envmap_top_row_is_world_zenith(tmp_path):
    env = np.zeros((16, 32, 3), dtype=np.float32)
    env[:8, :, 0] = 1.0  # upper hemisphere red
    env[8:, :, 2] = 1.0  # lower hemisphere blue
    K = intrinsics(8, 8, 20.0)
    base = frame_spec([], look_at_cv([0, 0, 0], [0, 0, 1], up=(0, 1, 0)), K, 8, 8, spp=4)
    up = replace(base, lighting=LightingSpec(envmap=env))
    down = replace(up, camera=replace(up.camera, T_world_cam=look_at_cv([0, 0, 0], [0, 0, -1], up=(0, 1, 0))))
    flipped = replace(up, lighting=LightingSpec(envmap=env, T_world_env=pose(rot([1, 0, 0], np.pi))))
    s_up, s_down, s_flip = (
        render_frame(s, camera="srgb").stokes[0].mean((0, 1)) for s in (up, down, flipped)
    )
    assert s_up[0] > 5 * s_up[2] and s_down[2] > 5 * s_down[0] and s_flip[2] > 5 * s_flip[0]
    assert render_frame(up).amodal_masks.shape == (0, 8, 8)


def test_bad_inputs_raise_naming_the_field(tmp_path):
    spec = _scene(tmp_path, spp=1)
    K = spec.camera.K.copy()
    K[0, 1] = 0.5
    with pytest.raises(ValueError, match=r"camera\.K.*skew"):
        render_frame(replace(spec, camera=replace(spec.camera, K=K)))
    K = spec.camera.K.copy()
    K[1, 1] *= 1.01
    with pytest.raises(ValueError, match=r"camera\.K.*non-square"):
        render_frame(replace(spec, camera=replace(spec.camera, K=K)))
    with pytest.raises(ValueError, match=r"render\.variant"):
        render_frame(replace(spec, render=RenderSpec(variant="scalar_spectral_polarized")))
    with pytest.raises(FileNotFoundError, match=r"instances\[1\]\.mesh_path"):
        render_frame(
            replace(spec, instances=[spec.instances[0], replace(spec.instances[1], mesh_path="/nope.ply")])
        )
    scaled = spec.instances[0].T_world_obj @ np.diag([2.0, 2.0, 2.0, 1.0])
    with pytest.raises(ValueError, match=r"instances\[0\]\.T_world_obj"):
        render_frame(replace(spec, instances=[replace(spec.instances[0], T_world_obj=scaled)]))
    with pytest.raises(ValueError, match=r"camera\.T_world_cam"):
        render_frame(replace(spec, camera=replace(spec.camera, T_world_cam=np.full((4, 4), np.nan))))
    with pytest.raises(ValueError, match=r"lighting\.envmap"):
        render_frame(replace(spec, lighting=LightingSpec(envmap=np.ones((4, 8), np.float32))))
    two_env = LightingSpec(envmap=np.ones((4, 8, 3), np.float32), emitters=[{"type": "constant"}])
    with pytest.raises(ValueError, match=r"lighting\.emitters\[0\].*environment"):
        render_frame(replace(spec, lighting=two_env))
    with pytest.raises(ValueError, match=r"threads"):
        render_frame(spec, threads=0)


def test_instances_with_identical_bsdfs_stay_separate(tmp_path):
    """Mitsuba's load_dict(optimize=True) merges identical objects; instances must survive it."""
    models = tmp_path / "models"
    models.mkdir()
    sph = sphere_ply(models, radius_mm=20.0, name="obj_000001.ply")
    _write_models_info(models, {1: trimesh.load(sph, process=False)})
    inst = [
        InstanceSpec(obj_id=1, mesh_path=str(sph), T_world_obj=pose(None, [x, 0.0, 0.03]), bsdf=dict(GREY))
        for x in (-0.04, 0.04)
    ]
    spec = frame_spec(
        inst, look_at_cv([0.0, -0.3, 0.1], [0.0, 0.0, 0.03]), intrinsics(48, 32, 50.0), 48, 32, spp=2
    )
    r = render_frame(spec)
    assert r.amodal_masks.shape[0] == 2
    left, right = (r.visib_index == 0), (r.visib_index == 1)
    assert left.sum() > 20 and right.sum() > 20
    # instance 0 sits at -x: in the image it is the left one
    assert np.mean(np.nonzero(left)[1]) < np.mean(np.nonzero(right)[1])
