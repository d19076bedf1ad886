"""datagen.reader.DatasetReader on a generated tiny dataset: values equal the files, errors name the file."""

from __future__ import annotations

import pickle
import shutil

import numpy as np
import OpenEXR
import pytest

from datagen import layout
from datagen.reader import DatasetError, DatasetReader
from datagen.writer import sensor_rng
from polarimetry.io import ExrError, PngError, read_png, read_stokes_exr, write_png, write_vector_exr
from polarimetry.sensor import CAMERA_PRESETS, simulate_sensor

from .generate_fixtures import shared_dataset

H, W = 40, 48


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return shared_dataset(tmp_path_factory)[1]


@pytest.fixture
def copy(root, tmp_path):
    dst = tmp_path / "ds"
    shutil.copytree(root, dst)
    return dst


def test_index_and_annotations(root):
    r = DatasetReader(root)
    assert r.splits() == ["train"]
    assert r.frames("train") == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert set(r.objects()) == set(r.models_info()) == {1, 2}
    assert r.objects()[2]["prior_eta"] == pytest.approx(1.35)
    cam = r.camera("train", 1, 0)
    sc = layout.read_scene_camera(root, "train", 1)[0]
    np.testing.assert_array_equal(cam["K"], sc["cam_K"])
    assert (cam["width"], cam["height"], cam["depth_scale"]) == (W, H, 0.1)
    gts = r.gt("train", 1, 0)
    bop = layout.read_scene_gt(root, "train", 1)[0]
    info = layout.read_scene_gt_info(root, "train", 1)[0]
    assert [g["gt_id"] for g in gts] == list(range(len(bop)))
    for g, b, i in zip(gts, bop, info):
        assert g["obj_id"] == b["obj_id"]
        np.testing.assert_array_equal(g["T_cam_obj_mm"][:3, :3], b["cam_R_m2c"])
        np.testing.assert_array_equal(g["T_cam_obj_mm"][:3, 3], b["cam_t_m2c"])
        np.testing.assert_array_equal(g["T_cam_obj_mm"][3], [0, 0, 0, 1])
        assert g["T_cam_obj_mm"].dtype == np.float64
        assert (g["bbox_obj"], g["bbox_visib"], g["px_count_visib"]) == (
            i["bbox_obj"], i["bbox_visib"], i["px_count_visib"]
        )  # fmt: skip
        assert g["visib_fract"] == i["visib_fract"]


def test_images(root):
    r = DatasetReader(root)
    d = root / "train/000001"
    S = r.stokes("train", 1, 0)
    assert S.shape == (4, H, W, 3) and S.dtype == np.float32
    np.testing.assert_array_equal(S, read_stokes_exr(d / "pol/000000.exr"))
    depth = r.depth_mm("train", 1, 0)
    assert depth.dtype == np.float32
    np.testing.assert_allclose(depth, read_png(d / "depth/000000.png") * 0.1, rtol=1e-6)
    n = r.normals("train", 1, 0)
    mv = r.mask_visib("train", 1, 0, 0)
    assert mv.dtype == bool and mv.any() and not (mv & ~r.mask("train", 1, 0, 0)).any()
    np.testing.assert_allclose(np.linalg.norm(n[mv], axis=1), 1.0, atol=1e-4)
    assert r.nocs("train", 1, 0)[mv].min() >= 0 and r.nocs("train", 1, 0)[mv].max() <= 1
    assert r.rgb("train", 1, 0).shape == (H, W, 3)


def test_raw_and_sensor_camera(root):
    r = DatasetReader(root)
    cam = r.sensor_camera()
    assert cam == CAMERA_PRESETS["IMX250MYR"]
    raw = r.raw("train", 0, 1)
    assert raw.dtype == np.uint16 and raw.shape == (H, W)
    # the mosaic is the sensor model applied to pol/ with the noise of the frame seed in dataset.json
    seed = next(f["seed"] for f in r.manifest["frames"] if (f["scene_id"], f["im_id"]) == (0, 1))
    np.testing.assert_array_equal(raw, simulate_sensor(r.stokes("train", 0, 1), cam, sensor_rng(seed)))


def test_no_raw_is_none(copy):
    for p in copy.rglob("raw/*.png"):
        p.unlink()
    assert DatasetReader(copy).raw("train", 0, 0) is None


def test_pickles(root):
    r = pickle.loads(pickle.dumps(DatasetReader(root)))
    np.testing.assert_array_equal(r.nocs("train", 0, 1), DatasetReader(root).nocs("train", 0, 1))


def test_missing_and_corrupt_files_named(copy):
    r = DatasetReader(copy)
    d = copy / "train/000000"
    (d / "pol/000001.exr").unlink()
    with pytest.raises(ExrError, match=r"pol/000001\.exr"):
        r.stokes("train", 0, 1)
    p = d / "nocs/000000.exr"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(ExrError, match=r"nocs/000000\.exr"):
        r.nocs("train", 0, 0)
    p = d / "depth/000000.png"
    p.write_bytes(p.read_bytes()[:60])
    with pytest.raises(PngError, match=r"depth/000000\.png"):
        r.depth_mm("train", 0, 0)
    with pytest.raises(KeyError, match="scene_gt.json.*im_id 9"):
        r.gt("train", 0, 9)
    with pytest.raises(FileNotFoundError, match="nowhere"):
        DatasetReader(copy / "nowhere")


def test_inconsistent_files_named(copy):
    r = DatasetReader(copy)
    d = copy / "train/000001"
    write_vector_exr(d / "normal/000001.exr", np.zeros((H, W + 2, 3), np.float32))
    with pytest.raises(DatasetError, match=r"normal/000001\.exr: shape \(40, 50, 3\)"):
        r.normals("train", 1, 1)
    bad = np.zeros((H, W), np.float32)
    bad[3, 4] = np.nan
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(hdr, {"X": bad, "Y": bad, "Z": bad}) as f:
        f.write(str(d / "nocs/000001.exr"))
    with pytest.raises(DatasetError, match=r"nocs/000001\.exr: contains NaN"):
        r.nocs("train", 1, 1)
    m = np.zeros((H, W), np.uint8)
    m[0, 0] = 128
    write_png(d / "mask_visib/000001_000000.png", m)
    with pytest.raises(DatasetError, match="mask_visib/000001_000000.png: mask values"):
        r.mask_visib("train", 1, 1, 0)
    write_png(d / "depth/000001.png", np.zeros((H, W, 3), np.uint8))
    with pytest.raises(DatasetError, match=r"depth/000001\.png"):
        r.depth_mm("train", 1, 1)


def test_verify_against_manifest(copy):
    d = copy / "train/000000"
    depth = read_png(d / "depth/000001.png")
    write_png(d / "depth/000001.png", depth + 1)  # decodes fine, different content
    assert DatasetReader(copy).depth_mm("train", 0, 1).shape == (H, W)
    with pytest.raises(DatasetError, match=r"depth/000001\.png: sha256"):
        DatasetReader(copy, verify=True).depth_mm("train", 0, 1)
    np.testing.assert_array_equal(  # untouched files still read under verify
        DatasetReader(copy, verify=True).nocs("train", 0, 1), DatasetReader(copy).nocs("train", 0, 1)
    )
