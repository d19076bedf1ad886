"""PoseDataset / loader on the tiny ray-cast dataset: sample index, targets, determinism, no GT in inputs."""

import json
import shutil

import numpy as np
import pytest
import torch
import trimesh

from datagen import layout
from datagen.reader import DatasetReader
from polarimetry import normal_priors, ray_frames
from training.crops import crop_intrinsics
from training.data import DeterministicSampler, PoseDataset, build_loader, collate
from training.modalities import assemble_inputs
from training.pose import allo_to_ego, rot6d_to_matrix, site_decode

from .fixtures import OBJ_BOX, OBJ_CYL, PRIOR_ETA, make_tiny_dataset, tiny_meshes_mm


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return make_tiny_dataset(tmp_path_factory.mktemp("tiny"), n_frames=3, with_raw=True)


def test_fixture_is_physically_consistent(tiny):
    # pure diffuse Stokes: the diffuse prior recovers the stored normal up to the azimuth ambiguity
    reader = DatasetReader(tiny)
    cam = reader.camera("train", 0, 0)
    d = ray_frames(cam["K"], cam["height"], cam["width"]).d
    S, n = reader.stokes("train", 0, 0)[:3].mean(-1).astype(np.float64), reader.normals("train", 0, 0)
    for g in reader.gt("train", 0, 0):
        m = reader.mask_visib("train", 0, 0, g["gt_id"])
        n_d, _, _ = normal_priors(S, PRIOR_ETA[g["obj_id"]], cam["K"])
        n_alt = 2 * (n_d * d).sum(-1, keepdims=True) * d - n_d  # azimuth + pi
        cos = np.maximum((n_d * n).sum(-1), (n_alt * n).sum(-1))[m]
        assert m.sum() > 50 and np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 0.1
        assert np.allclose(np.linalg.norm(n[m], axis=-1), 1, atol=1e-5) and ((n * d).sum(-1)[m] < 0).all()


def test_one_sample_per_visible_instance(tiny):
    reader = DatasetReader(tiny)
    expected = []
    for sid, iid in reader.frames("train"):
        for g in reader.gt("train", sid, iid):
            # visible fraction recomputed from the mask files (all objects lie inside the image)
            vis = reader.mask_visib("train", sid, iid, g["gt_id"]).sum()
            full = reader.mask("train", sid, iid, g["gt_id"]).sum()
            assert vis / full == pytest.approx(g["visib_fract"])
            if vis / full >= 0.1:
                expected.append((sid, iid, g["gt_id"]))
    ds = PoseDataset(tiny, "train", input_res=32, output_res=16, train=False)
    got = [(r.scene_id, r.im_id, r.gt_id) for r in ds.samples]
    assert got == expected and len(got) == 5  # the occluded cylinder of the last frame is left out
    ds0 = PoseDataset(tiny, "train", input_res=32, output_res=16, train=False, min_visib_fract=0.0)
    assert len(ds0) == 6


def test_targets_are_consistent(tiny):
    O = 16
    ds = PoseDataset(tiny, "train", input_res=32, output_res=O, train=True, seed=3)
    meshes = tiny_meshes_mm()
    info = DatasetReader(tiny).models_info()
    b = collate([ds[i] for i in range(len(ds))])
    for k in range(len(ds)):
        R, t = b["R_cam_obj"][k].double(), b["t_cam_obj_m"][k].double()
        # pose parametrisations decode to the GT pose
        assert torch.allclose(allo_to_ego(rot6d_to_matrix(b["rot6d_allo"][k].double()), t), R, atol=1e-5)
        t_dec = site_decode(
            b["site"][k].double(),
            b["K"][k].double(),
            b["roi_center_px"][k].double(),
            b["roi_size_px"][k].double(),
            b["diameter_m"][k].double(),
        )
        assert torch.allclose(t_dec, t, atol=1e-6)
        # NOCS target at output res maps back onto the model surface ...
        oid = int(b["obj_id"][k])
        inf = info[oid]
        m = b["mask_visib"][k, 0].bool().numpy()
        assert m.sum() >= 5
        nocs = b["nocs"][k].permute(1, 2, 0).numpy()[m]
        lo = np.array([inf[f"min_{a}"] for a in "xyz"])
        size = np.array([inf[f"size_{a}"] for a in "xyz"])
        p_obj_mm = lo + nocs * size
        _, dist, _ = trimesh.proximity.closest_point(meshes[oid], p_obj_mm)
        # the cylinder's target frame turns by any angle about its axis (consistent symmetric targets):
        # points of its 24 flat facets then lie up to the facets' sag r (1 - cos(pi / 24)) off the mesh
        tol = 0.05 + (20.0 * (1 - np.cos(np.pi / 24)) if oid == OBJ_CYL else 0.0)
        assert dist.max() < tol
        # ... and projects, with the output-res crop intrinsics, into the pixel that holds it
        Ko = crop_intrinsics(
            b["K"][k].double().numpy(), b["roi_center_px"][k].double().numpy(), float(b["roi_size_px"][k]), O
        )
        p_cam = p_obj_mm * 1e-3 @ R.numpy().T + t.numpy()
        uv = p_cam @ Ko.T
        uv = uv[:, :2] / uv[:, 2:]
        vv, uu = np.nonzero(m)
        half = 0.5 * O / float(b["roi_size_px"][k])  # nearest sampling: within half a source pixel
        assert np.abs(uv - np.stack([uu, vv], 1)).max() <= half + 1e-3
        # normals are unit, face the camera, and are 0 outside this instance's mask
        n = b["normals"][k].permute(1, 2, 0).numpy()
        assert np.allclose(np.linalg.norm(n[m], axis=1), 1, atol=1e-5) and (n[~m] == 0).all()
    assert b["model_points_m"].shape == (len(ds), 3000, 3)
    assert torch.equal(b["sym_R"][:, 0], torch.eye(3).expand(len(ds), 3, 3))
    counts = {int(o): int(c) for o, c in zip(b["obj_id"], b["sym_count"])}
    assert counts == {OBJ_BOX: 4, OBJ_CYL: 72}  # box: I + 3 flips; cylinder: {I, flip} x 36 steps
    R_sym = b["sym_R"][b["obj_id"] == OBJ_BOX][0, :4]
    assert torch.allclose(R_sym.transpose(-1, -2) @ R_sym, torch.eye(3).expand(4, 3, 3), atol=1e-6)
    assert torch.allclose(
        b["extent_m"][b["obj_id"] == OBJ_BOX][0], torch.tensor([0.06, 0.04, 0.03]), atol=1e-6
    )


def test_loader_order_is_deterministic_per_seed_and_epoch(tiny):
    ds = PoseDataset(tiny, "train", input_res=16, output_res=8, train=True, seed=1)

    def run(seed, epoch, **kw):
        batches = list(build_loader(ds, 2, True, seed, epoch, **kw))
        return [tuple(x) for b in batches for x in zip(b["im_id"].tolist(), b["gt_id"].tolist())], batches

    order, b1 = run(0, 0)
    again, b2 = run(0, 0)
    assert order == again and all(torch.equal(x["stokes"], y["stokes"]) for x, y in zip(b1, b2))
    assert len(order) == 4  # drop_last when shuffling
    orders = {tuple(run(0, e)[0]) for e in range(6)}
    assert len(orders) > 1  # epochs reshuffle
    # resume: skipping one batch gives the tail of the same order
    assert run(0, 0, start_batch=1)[0] == order[2:]
    # worker processes draw exactly what the main process draws
    order_w, bw = run(0, 0, num_workers=2)
    assert order_w == order and all(torch.equal(x["stokes"], y["stokes"]) for x, y in zip(b1, bw))
    # DDP-compatible: two ranks partition the (wrapped) order
    r0 = DeterministicSampler(5, True, 0, 2, num_replicas=2, rank=0).indices
    r1 = DeterministicSampler(5, True, 0, 2, num_replicas=2, rank=1).indices
    full = DeterministicSampler(5, True, 0, 2).indices
    assert len(r0) == len(r1) == 3 and sorted(set(r0 + r1)) == sorted(full) == list(range(5))
    assert [x for pair in zip(r0, r1) for x in pair][:5] == full
    # the augmentation draws depend on the epoch, not on the position in the batch
    ds.set_epoch(4)
    a = ds[2]["stokes"]
    ds.set_epoch(5)
    assert not np.array_equal(a, ds[2]["stokes"])
    ds.set_epoch(4)
    assert np.array_equal(a, ds[2]["stokes"])


def test_inputs_use_no_ground_truth(tiny, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(tiny, copy)
    rng = np.random.default_rng(0)
    from polarimetry.io import write_png, write_vector_exr

    for sid, iid in DatasetReader(copy).frames("train"):
        for kind in ("mask", "mask_visib"):
            for p in (layout.scene_dir(copy, "train", sid) / kind).glob(f"{iid:06d}_*.png"):
                write_png(p, np.where(rng.random((48, 64)) > 0.5, 255, 0).astype(np.uint8))
        for kind in ("normal", "nocs"):
            write_vector_exr(
                layout.frame_path(copy, "train", sid, kind, iid), rng.random((48, 64, 3)).astype(np.float32)
            )
    for train in (True, False):
        a = PoseDataset(tiny, "train", input_res=24, output_res=8, train=train, seed=2)
        b = PoseDataset(copy, "train", input_res=24, output_res=8, train=train, seed=2)
        ba, bb = collate([a[i] for i in range(len(a))]), collate([b[i] for i in range(len(b))])
        ia, ib = assemble_inputs(ba, "polrgb+phyn"), assemble_inputs(bb, "polrgb+phyn")
        for k in ("pol", "rgb", "aolp", "dolp", "priors", "valid_in", "K_crop", "coords2d"):
            assert torch.equal(ia[k], ib[k]), k
        assert not torch.equal(ba["mask_visib"], bb["mask_visib"])  # the alteration did reach the targets


def test_raw_source_matches_clean_stokes(tiny):
    clean = PoseDataset(tiny, "train", input_res=32, output_res=8, train=False)
    raw = PoseDataset(tiny, "train", input_res=32, output_res=8, train=False, source="raw")
    for i in range(len(clean)):
        s_c, s_r = clean[i]["stokes"], raw[i]["stokes"]
        assert s_r.shape == s_c.shape
        # calibrated: the mean S0 per colour agrees (noise, demosaicing and quantisation aside)
        assert np.allclose(s_r[0].mean((1, 2)), s_c[0].mean((1, 2)), rtol=0.08)


def test_detections_file(tiny, tmp_path):
    reader = DatasetReader(tiny)
    dets = []
    for sid, iid in reader.frames("train"):
        for g in reader.gt("train", sid, iid):
            if g["px_count_visib"] > 0:
                x, y, w, h = g["bbox_visib"]
                d = 1 if min(w, h) >= 10 else 0  # a detector's box: off by a pixel (IoU > 0.5)
                dets.append(
                    {
                        "scene_id": sid,
                        "image_id": iid,
                        "category_id": g["obj_id"],
                        "bbox": [x + d, y, w, h + d],
                        "score": 0.9,
                    }
                )
    dets.append({"scene_id": 0, "image_id": 0, "category_id": OBJ_BOX, "bbox": [0, 40, 5, 5], "score": 0.3})
    p = tmp_path / "dets.json"
    p.write_text(json.dumps(dets))
    ds = PoseDataset(tiny, "train", input_res=16, output_res=8, train=False, boxes=str(p))
    assert len(ds) == len(dets)
    matched = [r.gt_id for r in ds.samples]
    spurious = matched.index(-1)
    assert matched.count(-1) == 1 and ds.samples[spurious].bbox == (0, 40, 5, 5)
    s = ds[spurious]
    assert not s["has_gt"] and s["score"] == pytest.approx(0.3) and s["mask_visib"].sum() == 0
    assert all(
        reader.gt("train", r.scene_id, r.im_id)[r.gt_id]["obj_id"] == r.obj_id
        for r in ds.samples
        if r.gt_id >= 0
    )
    b = collate([ds[1 - min(spurious, 1)], ds[spurious]])
    assert b["has_gt"].tolist() == [True, False]
    with pytest.raises(ValueError, match="detection"):
        p.write_text(json.dumps([{"scene_id": 0, "image_id": 0, "bbox": [0, 0, 1, 1]}]))
        PoseDataset(tiny, "train", boxes=str(p))


def test_bad_arguments(tiny, tmp_path):
    with pytest.raises(ValueError, match="modality"):
        PoseDataset(tiny, "train", modality="depth")
    with pytest.raises(ValueError, match="source"):
        PoseDataset(tiny, "train", source="jpeg")
    no_raw = make_tiny_dataset(tmp_path / "noraw", n_frames=1)
    with pytest.raises(ValueError, match="sensor camera"):
        PoseDataset(no_raw, "train", source="raw")
    with pytest.raises(FileNotFoundError, match="split"):
        PoseDataset(no_raw, "val")


def test_site_targets_do_not_depend_on_the_focal_length(tmp_path):
    # the same layouts rendered at twice the resolution: twice the focal length and twice the box
    # sizes, the same crops up to pixel quantisation of the boxes
    small = make_tiny_dataset(tmp_path / "f1", n_frames=3, width=64, height=48)
    large = make_tiny_dataset(tmp_path / "f2", n_frames=3, width=128, height=96)
    a = PoseDataset(small, "train", input_res=16, output_res=4, train=False)
    b = PoseDataset(large, "train", input_res=16, output_res=4, train=False)
    assert [(r.im_id, r.gt_id) for r in a.samples] == [(r.im_id, r.gt_id) for r in b.samples]
    assert b.reader.camera("train", 0, 0)["K"][0, 0] == 2 * a.reader.camera("train", 0, 0)["K"][0, 0]
    for i in range(len(a)):
        sa, sb = a[i], b[i]
        assert sb["roi_size_px"] == pytest.approx(2 * sa["roi_size_px"], rel=0.15)
        # the box quantisation at 64 px (objects ~20 px wide) bounds the difference: z is a log ratio,
        # a focal-dependent target (GDR-Net's t_z s / out_res) would differ by ln 2 = 0.69 here
        assert abs(float(sa["site"][2] - sb["site"][2])) < 0.1
        assert np.abs(sa["site"][:2] - sb["site"][:2]).max() < 0.05
