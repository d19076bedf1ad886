"""datagen.writer: one real (tiny) render written to the layout, checked file by file.

The frame is rendered by the real renderer from a FrameSpec built here: a box cut by the image's
left border and a sphere in front of it, 48x40 px, 2 spp. gt_info of the truncated box is checked
against an independent render of the same camera on BOP's 3x canvas.
"""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import trimesh

from datagen import layout
from datagen.render import render_frame
from datagen.spec import CameraSpec, FrameSpec, InstanceSpec, LightingSpec, RenderSpec
from datagen.writer import (
    encode_depth,
    gt_info_entry,
    load_record,
    record_path,
    sensor_rng,
    verify_record,
    write_frame,
)
from polarimetry.io import read_png, read_stokes_exr, read_vector_exr
from polarimetry.sensor import CAMERA_PRESETS, simulate_sensor
from polarimetry.vis import tonemap_srgb8

W, H = 48, 40
# distinct BSDFs: Mitsuba's load_dict merges meshes with equal BSDFs by default (optimize=True)
PPLASTIC = {"type": "pplastic", "diffuse_reflectance": {"type": "rgb", "value": 0.2}, "int_ior": 1.5}
PPLASTIC_RED = {
    "type": "pplastic",
    "diffuse_reflectance": {"type": "rgb", "value": [0.5, 0.1, 0.1]},
    "int_ior": 1.5,
}
OBJECTS_INFO = {
    1: {"name": "box", "material": {"type": "pplastic"}, "transparent": False, "prior_eta": 1.5},
    2: {"name": "ball", "material": {"type": "pplastic"}, "transparent": False, "prior_eta": 1.5},
}


def _ply(path, mesh):
    path.write_bytes(trimesh.exchange.ply.export_ply(mesh, encoding="binary", vertex_normal=True))
    return str(path)


def _pose(R=None, t=(0, 0, 0)):
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T


def _spec(models, width=W, height=H, dcx=0.0, dcy=0.0, spp=2) -> FrameSpec:
    fx = 60.0
    K = np.array([[fx, 0, (W - 1) / 2 + 1.3 + dcx], [0, fx, (H - 1) / 2 - 0.7 + dcy], [0, 0, 1]])
    R = trimesh.transformations.rotation_matrix(0.5, [1, 1, 0])[:3, :3]
    box = InstanceSpec(1, models["box"], _pose(R, (-0.14, -0.01, 0.35)), PPLASTIC)  # crosses the left border
    ball = InstanceSpec(
        2, models["ball"], _pose(None, (-0.06, 0.0, 0.3)), PPLASTIC_RED
    )  # partly covers the box
    return FrameSpec(
        scene_id=3,
        im_id=7,
        camera=CameraSpec(K=K, width=width, height=height, T_world_cam=_pose(None, (0.0, 0.0, 0.0))),
        instances=[box, ball],
        shapes=[],
        lighting=LightingSpec(emitters=[{"type": "constant", "radiance": {"type": "rgb", "value": 1.0}}]),
        render=RenderSpec(spp=spp, max_depth=4, seed=11),
        seed=1234,
    )


@pytest.fixture(scope="module")
def frame(tmp_path_factory):
    d = tmp_path_factory.mktemp("models")
    models = {
        "box": _ply(d / "obj_000001.ply", trimesh.creation.box(extents=(80.0, 60.0, 40.0))),
        "ball": _ply(d / "obj_000002.ply", trimesh.creation.icosphere(subdivisions=3, radius=25.0)),
    }
    spec = _spec(models)
    return models, spec, render_frame(spec, threads=1)


@pytest.fixture(scope="module")
def written(frame, tmp_path_factory):
    _, spec, render = frame
    root = tmp_path_factory.mktemp("ds")
    cam = CAMERA_PRESETS["IMX250MYR"]
    rec = write_frame(root, "train", spec, render, OBJECTS_INFO, cam)
    return root, rec, cam


def test_files_at_layout_paths_and_hashes(written):
    root, rec, _ = written
    expected = {layout.frame_path(root, "train", 3, k, 7) for k in layout.FRAME_FILES}
    expected |= {
        layout.instance_path(root, "train", 3, k, 7, g) for k in layout.INSTANCE_FILES for g in (0, 1)
    }
    assert {root / p for p in rec["files"]} == expected
    on_disk = {p for p in root.rglob("*") if p.is_file() and ".records" not in p.parts}
    assert on_disk == expected  # nothing else (no temporaries)
    assert not verify_record(root, rec)
    assert load_record(root, "train", 3, 7) == json.loads(layout.to_json_bytes(rec))
    assert record_path(root, "train", 3, 7) == root / "train/000003/.records/000007.json"


def test_images_round_trip(written, frame):
    root, rec, cam = written
    _, spec, render = frame
    np.testing.assert_array_equal(
        read_stokes_exr(layout.frame_path(root, "train", 3, "pol", 7)), render.stokes
    )
    assert read_stokes_exr(layout.frame_path(root, "train", 3, "pol", 7)).shape == (4, H, W, 3)
    np.testing.assert_array_equal(
        read_png(layout.frame_path(root, "train", 3, "rgb", 7)), tonemap_srgb8(render.stokes[0])
    )
    np.testing.assert_array_equal(
        read_vector_exr(layout.frame_path(root, "train", 3, "normal", 7)), render.normals_cam
    )
    np.testing.assert_array_equal(
        read_vector_exr(layout.frame_path(root, "train", 3, "nocs", 7)), render.nocs
    )
    # raw: the frame's own sensor generator reproduces it; another seed gives other noise
    raw = read_png(layout.frame_path(root, "train", 3, "raw", 7))
    assert raw.dtype == np.uint16 and raw.shape == (H, W)
    np.testing.assert_array_equal(raw, simulate_sensor(render.stokes, cam, sensor_rng(spec.seed)))
    assert np.any(raw != simulate_sensor(render.stokes, cam, sensor_rng(spec.seed + 1)))


def test_depth_png_in_mm(written, frame):
    root, rec, _ = written
    _, _, render = frame
    d = read_png(layout.frame_path(root, "train", 3, "depth", 7))
    assert d.dtype == np.uint16
    depth_mm = d * rec["camera"]["depth_scale"]
    hit = render.depth_m > 0
    assert hit.any() and np.all(d[~hit] == 0)
    assert np.abs(depth_mm[hit] - render.depth_m[hit] * 1000.0).max() <= 0.05 + 1e-6


def test_encode_depth_range():
    d_m = np.array([[0.0, 1.23456, 6.5535], [6.5536, np.nan, 7.0]], dtype=np.float32)
    q, n_over = encode_depth(d_m, 0.1)
    assert q.dtype == np.uint16
    assert q[0, 1] == 12346 and q[0, 2] == 65535  # 1234.56 mm -> 12345.6 -> 12346; 6553.5 mm fits
    assert q[0, 0] == 0 and q[1, 1] == 0
    assert q[1, 0] == 0 and q[1, 2] == 0 and n_over == 2  # beyond 6553.5 mm: 0 and counted


def test_masks_and_gt(written, frame):
    root, rec, _ = written
    _, spec, render = frame
    for g in range(2):
        m = read_png(layout.instance_path(root, "train", 3, "mask", 7, g))
        mv = read_png(layout.instance_path(root, "train", 3, "mask_visib", 7, g))
        assert m.dtype == np.uint8 and set(np.unique(m)) <= {0, 255}
        np.testing.assert_array_equal(m == 255, render.amodal_masks[g])
        np.testing.assert_array_equal(mv == 255, render.visib_index == g)
        gt = rec["gt"][g]
        T = np.linalg.inv(spec.camera.T_world_cam) @ spec.instances[g].T_world_obj
        np.testing.assert_allclose(np.reshape(gt["cam_R_m2c"], (3, 3)), T[:3, :3], atol=1e-12)
        np.testing.assert_allclose(gt["cam_t_m2c"], T[:3, 3] * 1000.0, atol=1e-9)
        info = rec["gt_info"][g]
        assert info["px_count_visib"] == int((render.visib_index == g).sum()) > 0
        vs, us = np.nonzero(render.visib_index == g)
        assert info["bbox_visib"] == [us.min(), vs.min(), us.max() - us.min(), vs.max() - vs.min()]
    # the ball is fully inside the image: nothing truncated
    ball = rec["gt_info"][1]
    assert ball["px_count_all"] == int(render.amodal_masks[1].sum())
    assert ball["visib_fract"] == 1.0  # in front of everything
    assert rec["gt_info"][0]["visib_fract"] < 1.0


def test_gt_info_truncated_matches_3x_canvas_render(written, frame):
    """px_count_all / bbox_obj of the box cut by the border vs the amodal mask of a 3x-canvas render."""
    _, rec, _ = written
    models, spec, render = frame
    assert render.amodal_masks[0][:, 0].any()  # the box really is truncated
    big = _spec(models, width=3 * W, height=3 * H, dcx=W, dcy=H, spp=1)
    big_render = render_frame(big, threads=1)
    # the middle of the big canvas is the image: same rays, same masks
    np.testing.assert_array_equal(big_render.amodal_masks[:, H : 2 * H, W : 2 * W], render.amodal_masks)
    vs, us = np.nonzero(big_render.amodal_masks[0])
    info = rec["gt_info"][0]
    assert abs(info["px_count_all"] - len(us)) <= 1  # a pixel-centre tie on a triangle edge at most
    bbox_ref = [us.min() - W, vs.min() - H, us.max() - us.min(), vs.max() - vs.min()]
    assert info["bbox_obj"] == bbox_ref
    assert info["bbox_obj"][0] < 0  # extends past the left border, as in BOP
    assert info["visib_fract"] == pytest.approx(info["px_count_visib"] / info["px_count_all"])
    assert info["px_count_all"] > int(render.amodal_masks[0].sum())


def test_gt_info_entry_rules():
    amodal = np.zeros((5, 6), bool)
    amodal[1:4, 2:5] = True
    visib = amodal.copy()
    visib[1, :] = False
    depth_valid = np.ones((5, 6), bool)
    depth_valid[3, 4] = False
    e = gt_info_entry(amodal, visib, depth_valid)
    assert e == {
        "bbox_obj": [2, 1, 2, 2],  # BOP: w = x_max - x_min
        "bbox_visib": [2, 2, 2, 1],
        "px_count_all": 9,
        "px_count_valid": 8,
        "px_count_visib": 6,
        "visib_fract": 6 / 9,
    }
    hidden = gt_info_entry(amodal, np.zeros_like(visib), depth_valid)
    assert hidden["bbox_obj"] == [-1, -1, -1, -1] and hidden["bbox_visib"] == [-1, -1, -1, -1]
    assert hidden["visib_fract"] == 0.0


def test_scene_camera_entry(written, frame):
    _, rec, _ = written
    _, spec, _ = frame
    c = rec["camera"]
    np.testing.assert_array_equal(np.reshape(c["cam_K"], (3, 3)), spec.camera.K)
    assert (c["width"], c["height"], c["depth_scale"]) == (W, H, 0.1)
    T_cw = np.linalg.inv(spec.camera.T_world_cam)
    np.testing.assert_allclose(np.reshape(c["cam_R_w2c"], (3, 3)), T_cw[:3, :3])
    np.testing.assert_allclose(c["cam_t_w2c"], T_cw[:3, 3] * 1000.0)


def test_byte_deterministic(frame, written, tmp_path):
    root, rec, cam = written
    _, spec, render = frame
    rec2 = write_frame(tmp_path, "train", spec, copy.deepcopy(render), OBJECTS_INFO, cam)
    assert rec2["files"] == rec["files"]
    assert record_path(tmp_path, "train", 3, 7).read_bytes() == record_path(root, "train", 3, 7).read_bytes()


def test_corruption_detected(frame, tmp_path):
    _, spec, render = frame
    rec = write_frame(tmp_path, "train", spec, render, OBJECTS_INFO)
    assert "train/000003/raw/000007.png" not in rec["files"]  # no sensor model, no raw/
    p = layout.frame_path(tmp_path, "train", 3, "nocs", 7)
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))
    assert verify_record(tmp_path, rec) == ["train/000003/nocs/000007.exr"]
    layout.instance_path(tmp_path, "train", 3, "mask", 7, 1).unlink()
    assert "train/000003/mask/000007_000001.png" in verify_record(tmp_path, rec)


def test_bad_input_names_field(frame, tmp_path):
    _, spec, render = frame
    bad = copy.copy(render)
    bad.depth_m = render.depth_m[:-1]
    with pytest.raises(ValueError, match="FrameRender.depth_m"):
        write_frame(tmp_path, "train", spec, bad, OBJECTS_INFO)
    bad = copy.copy(render)
    bad.normals_cam = render.normals_cam.copy()
    bad.normals_cam[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="normals_cam: non-finite"):
        write_frame(tmp_path, "train", spec, bad, OBJECTS_INFO)
    with pytest.raises(ValueError, match="obj_id 2"):
        write_frame(tmp_path, "train", spec, render, {1: OBJECTS_INFO[1]})
    assert not any(tmp_path.rglob("*.*"))  # validation happens before any file is written
