"""datagen.sampling / envmaps: determinism, physical placement, cameras that see the objects, envmaps."""

from __future__ import annotations

import copy
import dataclasses

import cv2
import numpy as np
import pytest
import trimesh

from datagen.config import load_config
from datagen.envmaps import direction, envmap_directions, make_environment, make_lights
from datagen.sampling import (
    SamplingError,
    frame_rng,
    frame_seeds,
    look_at,
    plan_frames,
    prepare_objects,
    sample_frame,
)

CFG = {
    "dataset": {
        "seed": 3,
        "splits": {
            "train": {"scenes": 3, "frames_per_scene": 4},
            "test": {"scenes": 1, "frames_per_scene": 2},
        },
    },
    "objects": [
        {"name": "cup", "obj_id": 1, "count": [1, 2]},
        {"name": "fork", "obj_id": 4},
        {"name": "can", "obj_id": 3},
    ],
    "support": {"height": 0.05, "size": [0.8, 0.8]},
    "placement": {"area": [0.4, 0.4], "min_gap": 0.002},
    "distractors": {"count": [2, 3]},
    "camera": {
        "preset": "IMX250_612x512",
        "resize": [160, 128],
        "distance": [0.5, 0.7],
        "visible_fraction": 1.0,
        "margin_px": 2.0,
    },
    "lighting": {
        "envmap": {"resolution": [32, 64], "blobs": {"radius": [6, 8]}},
        "lights": [{"type": "point"}, {"type": "area", "count": [1, 1]}],
    },
}


@pytest.fixture(scope="module")
def setup():
    cfg = load_config(CFG)
    return cfg, prepare_objects(cfg)


def _equal(a, b) -> bool:
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(
            _equal(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
        )
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    return a == b


def test_rng_and_seeds_are_pure():
    a, b = frame_rng(1, 2, 3, "train").random(4), frame_rng(1, 2, 3, "train").random(4)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, frame_rng(1, 2, 4, "train").random(4))
    assert not np.array_equal(a, frame_rng(1, 2, 3, "test").random(4))
    s = frame_seeds(1, "train", 2, 3)
    assert s == frame_seeds(1, "train", 2, 3) and s != frame_seeds(1, "train", 2, 4)
    assert all(0 <= x < 2**32 for x in s)


def test_plan_frames(setup):
    cfg, _ = setup
    plan = plan_frames(cfg)
    assert len(plan) == 3 * 4 + 2 and plan[0] == ("train", 0, 0) and plan[-1] == ("test", 0, 1)
    assert len(set(plan)) == len(plan)


def test_same_arguments_same_spec_and_scene_semantics(setup, tmp_path):
    cfg, objects = setup
    a = sample_frame(cfg, objects, tmp_path / "models", "train", 1, 2)
    b = sample_frame(load_config(CFG), prepare_objects(load_config(CFG)), tmp_path / "models", "train", 1, 2)
    assert _equal(a, b)
    c = sample_frame(cfg, objects, tmp_path / "models", "train", 1, 3)  # same scene, next frame
    assert not np.allclose(a.camera.T_world_cam, c.camera.T_world_cam)
    assert len(a.instances) == len(c.instances)
    for x, y in zip(a.instances, c.instances):
        assert x.obj_id == y.obj_id and np.array_equal(x.T_world_obj, y.T_world_obj) and x.bsdf == y.bsdf
    assert _equal(a.shapes, c.shapes) and np.array_equal(a.lighting.envmap, c.lighting.envmap)
    assert a.render.seed != c.render.seed and a.seed != c.seed
    d = sample_frame(cfg, objects, tmp_path / "models", "train", 2, 2)  # another scene
    assert not all(np.allclose(x.T_world_obj, y.T_world_obj) for x, y in zip(a.instances, d.instances))
    assert a.instances[0].mesh_path == str(tmp_path / "models" / "obj_000001.ply")


def test_objects_rest_on_the_table_without_intersection(setup, tmp_path):
    cfg, objects = setup
    z_table = cfg.support.height
    for scene in range(3):
        spec = sample_frame(cfg, objects, tmp_path, "train", scene, 0)
        ids = [i.obj_id for i in spec.instances]
        assert {1, 3, 4} <= set(ids) and len(ids) <= 4
        manager = trimesh.collision.CollisionManager()  # second, independent collision check
        ax, ay = cfg.placement.area
        for k, inst in enumerate(spec.instances):
            T = inst.T_world_obj
            R = T[:3, :3]
            assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)
            v = (np.asarray(objects[inst.obj_id].mesh_mm.vertices) * 1e-3) @ R.T + T[:3, 3]
            assert abs(v[:, 2].min() - z_table) <= 0.5e-3, "resting on the table"
            assert np.all(np.abs(v[:, 0]) <= ax / 2 + 1e-9) and np.all(np.abs(v[:, 1]) <= ay / 2 + 1e-9)
            solid = objects[inst.obj_id].solid_mm()
            manager.add_object(f"i{k}", trimesh.Trimesh(np.asarray(solid.vertices) * 1e-3, solid.faces), T)
        for sh in spec.shapes:  # distractor spheres / boxes join the check
            if sh.name.startswith("distractor") and sh.mitsuba["type"] in ("sphere", "cube"):
                M = np.array(sh.mitsuba["to_world"])
                prim = (
                    trimesh.creation.icosphere(3)
                    if sh.mitsuba["type"] == "sphere"
                    else trimesh.creation.box((2, 2, 2))
                )
                prim.apply_transform(M)
                assert prim.vertices[:, 2].min() == pytest.approx(z_table, abs=2e-3)
                manager.add_object(sh.name, prim)
        assert not manager.in_collision_internal(), f"scene {scene}: intersecting objects"


def test_camera_sees_the_objects(setup, tmp_path):
    """Every annotated object's centre projects inside the image (visible_fraction 1), checked with OpenCV."""
    cfg, objects = setup
    for scene, im in [(0, 0), (0, 1), (1, 0), (2, 3)]:
        spec = sample_frame(cfg, objects, tmp_path, "train", scene, im)
        cam = spec.camera
        T_cam_world = np.linalg.inv(cam.T_world_cam)
        assert cam.T_world_cam[2, 3] > cfg.support.height  # above the table
        rvec, _ = cv2.Rodrigues(T_cam_world[:3, :3])
        for inst in spec.instances:
            v = np.asarray(objects[inst.obj_id].mesh_mm.vertices) * 1e-3
            c_obj = (v.min(0) + v.max(0)) / 2
            c_w = inst.T_world_obj[:3, :3] @ c_obj + inst.T_world_obj[:3, 3]
            uv, _ = cv2.projectPoints(c_w[None], rvec, T_cam_world[:3, 3], cam.K, None)
            u, v_ = uv.ravel()
            assert 2 - 0.5 <= u <= cam.width - 2.5 and 2 - 0.5 <= v_ <= cam.height - 2.5, (
                scene,
                im,
                inst.obj_id,
            )
            assert (T_cam_world[:3, :3] @ c_w + T_cam_world[:3, 3])[2] > 0
        assert (cam.width, cam.height) == (160, 128)


def test_look_at_axes():
    T = look_at(np.array([1.0, 0, 0]), np.zeros(3))
    assert np.allclose(T[:3, 2], [-1, 0, 0]) and np.allclose(T[:3, 1], [0, 0, -1])  # forward, image down
    assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)
    Tr = look_at(np.array([1.0, 0, 0]), np.zeros(3), roll_deg=90)
    assert np.allclose(Tr[:3, 2], T[:3, 2]) and np.allclose(Tr[:3, 0], T[:3, 1])


def test_crowded_table_raises_naming_the_objects(tmp_path):
    d = {
        "objects": [{"name": "bottle", "obj_id": 6, "count": [30, 30]}],
        "support": {"size": [0.1, 0.1]},
        "placement": {"area": [0.1, 0.1], "max_tries": 10, "max_layouts": 2},
    }
    cfg = load_config(d)
    with pytest.raises(
        SamplingError, match=r"could not place \d+ of 30 objects.*x bottle \(obj_id 6, objects\[0\]\)"
    ):
        sample_frame(cfg, prepare_objects(cfg), tmp_path, "train", 0, 0)


@pytest.mark.parametrize(
    "camera, reason",
    [({"elevation": [-60, -30]}, "below the table: 20"), ({"distance": [80, 90]}, "objects not in view: 20")],
)
def test_camera_that_cannot_see_raises(tmp_path, camera, reason):
    d = {"objects": [{"name": "can", "obj_id": 3}], "camera": {"max_tries": 20, **camera}}
    cfg = load_config(d)
    with pytest.raises(SamplingError, match=rf"camera sees no object.*{reason}"):
        sample_frame(cfg, prepare_objects(cfg), tmp_path, "train", 0, 0)


def test_walls_keep_the_camera_inside(tmp_path):
    d = copy.deepcopy(CFG)
    d["background"] = {"walls": [4, 4], "distance": [0.9, 0.9]}
    d["distractors"] = {"count": [0, 0]}
    cfg = load_config(d)
    objects = prepare_objects(cfg)
    for im in range(3):
        spec = sample_frame(cfg, objects, tmp_path, "train", 0, im)
        walls = [s for s in spec.shapes if s.name.startswith("wall")]
        assert len(walls) == 4
        for w in walls:
            M = np.array(w.mitsuba["to_world"])
            n = M[:3, 2] / np.linalg.norm(M[:3, 2])  # rectangle normal
            assert np.isclose(np.linalg.det(M[:3, :3] / np.linalg.norm(M[:3, :3], axis=0)), 1.0)
            assert n @ (spec.camera.T_world_cam[:3, 3] - M[:3, 3]) > 0, "camera in front of every wall"
            assert n @ (np.zeros(3) - M[:3, 3]) > 0, "walls face the table"


# ------------------------------------------------------------------------------------- envmaps


def _env_cfg(**changes):
    d = {
        "objects": [{"name": "can", "obj_id": 3}],
        "lighting": {"envmap": {"resolution": [64, 128], **changes}},
    }
    return load_config(d).lighting.envmap


def test_envmap_deterministic_finite_and_blob_brightest():
    cfg = _env_cfg(
        blobs={"count": [1, 1], "intensity": [80, 100], "radius": [4, 5]},
        softboxes={"count": [2, 2], "intensity": [2, 5]},
    )
    a, b = make_environment(cfg, np.random.default_rng(4)), make_environment(cfg, np.random.default_rng(4))
    assert np.array_equal(a.radiance, b.radiance) and np.array_equal(a.T_world_env, b.T_world_env)
    assert not np.array_equal(a.radiance, make_environment(cfg, np.random.default_rng(5)).radiance)
    img = a.radiance
    assert img.dtype == np.float32 and img.shape == (64, 128, 3)
    assert np.all(np.isfinite(img)) and np.all(img >= 0)
    dirs = envmap_directions(64, 128)
    blob = next(s for s in a.sources if s["kind"] == "blob")
    i, j = np.unravel_index(np.argmax(img.sum(-1)), img.shape[:2])
    ang = np.degrees(np.arccos(np.clip(dirs[i, j] @ np.array(blob["direction_env"]), -1, 1)))
    assert ang <= blob["radius_deg"] + 180 / 63, "the brightest pixel lies in the blob"
    for sb in (s for s in a.sources if s["kind"] == "softbox"):  # soft-box centres are lit by the box
        k = np.argmax(dirs.reshape(-1, 3) @ np.array(sb["direction_env"]))
        assert img.reshape(-1, 3)[k].sum() >= 0.9 * np.sum(sb["radiance"])
    # sky: zenith row bluer than the horizon default, ground darker than sky
    assert img[0, :, 2].mean() > img[-1, :, 2].mean()


def test_envmap_convention_matches_mitsuba():
    """The blob's world direction (T_world_env @ direction_env) is where Mitsuba's envmap is brightest."""
    import drjit as dr
    import mitsuba as mi

    from datagen.mitsuba_scene import envmap_dict
    from datagen.spec import LightingSpec

    mi.set_variant("llvm_ad_spectral_polarized")
    cfg = _env_cfg(
        blobs={"count": [1, 1], "intensity": [100, 100], "radius": [5, 5], "elevation": [30, 50]},
        softboxes={"count": [0, 0]},
        rotation=[70, 70],
    )
    env = make_environment(cfg, np.random.default_rng(0))
    emitter = mi.load_dict(envmap_dict(LightingSpec(env.radiance, 1.0, env.T_world_env)))
    blob_w = env.T_world_env[:3, :3] @ np.array(env.sources[0]["direction_env"])
    probes = np.stack([blob_w, -blob_w, direction(0, 40), np.array([0, 0, 1.0])])
    si = dr.zeros(mi.SurfaceInteraction3f, len(probes))
    si.wi = mi.Vector3f(*(-probes.T))  # eval looks along -wi
    si.wavelengths = mi.UnpolarizedSpectrum(550.0)
    val = np.array(mi.unpolarized_spectrum(emitter.eval(si))[0])
    assert val[0] > 50 and val[0] > 20 * val[1:].max()


def test_lights_face_the_target():
    cfg = load_config({**CFG, "lighting": {"lights": [{"type": "area", "count": [2, 2]}, {"type": "point"}]}})
    target = np.array([0.1, -0.1, 0.05])
    lights = make_lights(cfg.lighting.lights, target, np.random.default_rng(0))
    assert [x["type"] for x in lights] == ["rectangle", "rectangle", "point"]
    for x in lights[:2]:
        M = np.array(x["to_world"])
        n = M[:3, 2] / np.linalg.norm(M[:3, 2])
        assert np.allclose(n, (target - M[:3, 3]) / np.linalg.norm(target - M[:3, 3]))
    p = np.array(lights[2]["position"])
    assert 0.6 <= np.linalg.norm(p - target) <= 1.5 and p[2] > target[2]
