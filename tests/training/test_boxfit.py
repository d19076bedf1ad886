"""Translation fitted to the 2D box (training.boxfit): closed-form sphere boxes, occluded edges, the
dataset writer's own boxes, and predict's --translation box."""

import numpy as np
import pytest
import torch

from datagen.layout import read_scene_gt_info
from eval.results import read_bop_results
from polar6d.cli import main as cli_main
from training.boxfit import (
    BoxFitConfig,
    box_edges_px,
    fit_translation_to_box,
    model_hulls_m,
    silhouette_points,
)
from training.data import PoseDataset, build_loader
from training.pose import allo_to_ego, ego_to_allo
from training.predict import box_translation, decode_pose, predict
from training.templates import fibonacci_sphere

from .fixtures import make_tiny_dataset
from .test_predict import trained  # noqa: F401 (the module fixture: a tiny dataset and checkpoint)

K = np.array([[450.0, 0, 160.3], [0, 450.0, 127.6], [0, 0, 1]])


def _sphere(radius_m: float, n: int = 20000) -> np.ndarray:
    """Fibonacci points on a sphere about the origin. Shape: -> (n, 3)."""
    return radius_m * fibonacci_sphere(n)


def _sphere_box(radius_m: float, z_m: float, quantise: bool) -> list[float]:
    """BOP box of a sphere on the optical axis at depth z: its image is the circle of radius
    rho = f r / sqrt(z^2 - r^2) about the principal point; a pixel is covered when its centre is inside,
    so the box spans ceil(c - rho) .. floor(c + rho) (exact edges c -+ rho -+ 1/2 without ``quantise``)."""
    rho = K[0, 0] * radius_m / np.sqrt(z_m**2 - radius_m**2)
    c = K[:2, 2]
    if quantise:
        lo, hi = np.ceil(c - rho), np.floor(c + rho)
    else:
        lo, hi = c - rho + 0.5, c + rho - 0.5
    return [lo[0], lo[1], hi[0] - lo[0], hi[1] - lo[1]]


def test_sphere_box_gives_the_closed_form_depth():
    X = silhouette_points(_sphere(0.05))
    t_true = np.array([0.0, 0.0, 0.7])
    box = _sphere_box(0.05, 0.7, quantise=False)
    t, kind = fit_translation_to_box(np.eye(3), np.array([0.02, -0.01, 0.9]), box, X, K)
    assert kind == "full"
    np.testing.assert_allclose(t, t_true, atol=2e-4 * 0.7)  # the point sampling of the sphere


def test_quantised_sphere_boxes_give_unbiased_depth_within_a_pixel():
    X = silhouette_points(_sphere(0.05))
    rel = []
    for z in np.linspace(0.5, 0.9, 41):
        box = _sphere_box(0.05, z, quantise=True)
        t, _ = fit_translation_to_box(
            np.eye(3), np.array([0, 0, 1.1 * z]), box, X, K, BoxFitConfig(full_tol_px=1.0)
        )
        rel.append(t[2] / z - 1)
    rel = np.array(rel)
    rho_min = K[0, 0] * 0.05 / 0.9
    assert np.abs(rel).max() < 1.0 / rho_min  # one pixel of the box's half-width
    assert abs(rel.mean()) < 0.2 / rho_min  # no half-pixel bias


def _pose():
    ang = 0.6
    R = torch.tensor(
        [[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]], dtype=torch.float64
    )
    R = R @ torch.tensor([[1, 0, 0], [0, np.cos(0.4), -np.sin(0.4)], [0, np.sin(0.4), np.cos(0.4)]])
    t = torch.tensor([0.06, -0.03, 0.65], dtype=torch.float64)
    return ego_to_allo(R, t).numpy(), t.numpy()


def _box_points():
    g = np.linspace(-1, 1, 9)
    pts = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    return pts[np.abs(pts).max(1) == 1] * np.array([0.06, 0.04, 0.025])  # the surface of a 12 x 8 x 5 cm box


def test_off_axis_pose_is_recovered_from_its_box_and_follows_the_allocentric_rotation():
    R_allo, t_true = _pose()
    X = silhouette_points(_box_points())
    e = box_edges_px(R_allo, t_true, X, K)
    box = [e[0], e[1], e[2] - e[0], e[3] - e[1]]
    t, kind = fit_translation_to_box(R_allo, t_true * np.array([0.9, 1.1, 1.2]), box, X, K)
    assert kind == "full"
    np.testing.assert_allclose(t, t_true, atol=1e-7)
    # the egocentric rotation depends on t: a box fit with a frozen egocentric R would not match
    R_wrong = allo_to_ego(torch.tensor(R_allo), torch.tensor(t_true * np.array([1.5, 1, 1]))).numpy()
    assert not np.allclose(
        box_edges_px(ego_to_allo(torch.tensor(R_wrong), torch.tensor(t_true)).numpy(), t_true, X, K), e
    )


def test_one_occluded_edge_is_dropped_two_fall_back_to_site():
    R_allo, t_true = _pose()
    X = silhouette_points(_box_points())
    e = box_edges_px(R_allo, t_true, X, K)
    t_site = t_true * np.array([1.0, 1.0, 1.1])
    cut = [e[0], e[1], e[2] - e[0] - 9.0, e[3] - e[1]]  # the right side hidden by an occluder
    t, kind = fit_translation_to_box(R_allo, t_site, cut, X, K)
    assert kind == "drop_one"
    np.testing.assert_allclose(t, t_true, atol=1e-6)
    # right and bottom cut: three-edge fits explain it with either side hidden; the one nearest SITE's
    # depth is taken, and none farther than max_log_dz from it
    cut2 = [e[0], e[1], e[2] - e[0] - 9.0, e[3] - e[1] - 3.0]
    t, kind = fit_translation_to_box(R_allo, t_site, cut2, X, K)
    assert kind == "drop_one" and abs(np.log(t[2] / t_site[2])) <= BoxFitConfig().max_log_dz
    t, kind = fit_translation_to_box(R_allo, t_site, cut2, X, K, BoxFitConfig(max_log_dz=0.01))
    assert kind == "site" and np.array_equal(t, t_site)
    # a box wider than the projection on both sides: no three edges leave the fourth's projection outside
    # it except the top or bottom (a nearer object, partly hidden above or below)
    wide = [e[0] - 6.0, e[1], e[2] - e[0] + 12.0, e[3] - e[1]]
    t, kind = fit_translation_to_box(R_allo, t_site, wide, X, K)
    assert kind == "drop_one" and t[2] < t_true[2]
    # a degenerate box or SITE depth changes nothing
    assert fit_translation_to_box(R_allo, t_site, [10, 10, 0, 5], X, K)[1] == "site"
    bad = np.array([0.0, 0.0, np.nan])
    assert fit_translation_to_box(R_allo, bad, cut, X, K)[1] == "site"


def test_an_edge_on_the_image_border_is_the_one_dropped():
    R_allo, t_true = _pose()
    X = silhouette_points(_box_points())
    e = box_edges_px(R_allo, t_true, X, K)
    W, H = int(e[2]) - 8, int(e[3]) - 5  # the object runs past the right (and, below, the bottom) border
    t_site = t_true * np.array([1.0, 1.0, 1.1])
    right_cut = [e[0], e[1], (W - 1) - e[0], e[3] - e[1]]
    t, kind = fit_translation_to_box(R_allo, t_site, right_cut, X, K, image_wh=(W, 400))
    assert kind == "drop_one"
    np.testing.assert_allclose(t, t_true, atol=1e-6)
    corner_cut = [e[0], e[1], (W - 1) - e[0], (H - 1) - e[1]]
    t, kind = fit_translation_to_box(R_allo, t_site, corner_cut, X, K, image_wh=(W, H))
    assert kind == "site" and np.array_equal(t, t_site)
    # inside the image the same box is an ordinary one: the border rule does not fire
    e_box = [e[0], e[1], e[2] - e[0], e[3] - e[1]]
    assert fit_translation_to_box(R_allo, t_site, e_box, X, K, image_wh=(640, 480))[1] == "full"


def test_writer_boxes_of_unoccluded_instances_give_the_gt_translation(tmp_path):
    """The tiny dataset's own masks -> bbox_visib (datagen's BOP writer), GT rotation: the box fit lands
    within a pixel's worth of depth of the GT; its error is far below SITE's scale of 1e-1."""
    root = make_tiny_dataset(tmp_path / "d", n_frames=3, width=192, height=144)
    ds = PoseDataset(root, "train", input_res=32, output_res=8, train=False, augment=False)
    batch = next(iter(build_loader(ds, len(ds), shuffle=False, seed=0, epoch=0)))
    hulls = model_hulls_m(ds.reader, ds.obj_ids)
    out = {"rot6d": batch["rot6d_allo"], "site": batch["site"]}
    _, t_gt = decode_pose(out, batch)
    t_site = t_gt * torch.tensor([1.0, 1.0, 1.15], dtype=torch.float64)
    R, t, kinds = box_translation(out, batch, t_site, hulls, BoxFitConfig(full_tol_px=1.0))
    gt_info = read_scene_gt_info(root, "train", 0)
    visib = torch.tensor(
        [gt_info[int(i)][int(g)]["visib_fract"] for i, g in zip(batch["im_id"], batch["gt_id"], strict=True)]
    )
    full = torch.tensor([k == "full" for k in kinds])
    assert full[visib > 0.99].float().mean() > 0.5  # unoccluded boxes are explained by their rotation
    rel = (t[:, 2] / batch["t_cam_obj_m"][:, 2].double() - 1).abs()
    assert full.any() and rel[full].max() < 0.02  # vs 0.15 at the start
    np.testing.assert_allclose(R[full].numpy(), batch["R_cam_obj"][full].double().numpy(), atol=2e-3)


def test_predict_translation_box_writes_the_fitted_poses(trained, tmp_path, capsys):  # noqa: F811
    root, ckpt = trained
    args = ["predict", "--checkpoint", str(ckpt), "--data", str(root), "--split", "train", "--no-progress"]
    site, box = tmp_path / "site.csv", tmp_path / "box.csv"
    assert cli_main(args + ["--out", str(site), "--gt-boxes"]) == 0
    assert cli_main(args + ["--out", str(box), "--gt-boxes", "--translation", "box"]) == 0
    line = [x for x in capsys.readouterr().out.splitlines() if "fitted to the box" in x]
    assert len(line) == 1
    counts = dict(kv.rsplit(" ", 1) for kv in line[0].split(": ", 2)[2].split(", "))
    a, b = read_bop_results(site), read_bop_results(box)
    assert sum(int(v) for v in counts.values()) == len(a) == len(b)
    changed = sum(not np.allclose(x.t_mm, y.t_mm) for x, y in zip(a, b, strict=True))
    assert changed == len(a) - int(counts["site"])
    for x in b:
        np.testing.assert_allclose(x.R @ x.R.T, np.eye(3), atol=1e-6)
    assert cli_main(args + ["--out", str(tmp_path / "x.csv"), "--gt-boxes", "--translation", "pnp"]) == 2
    assert "--translation: invalid choice: 'pnp'" in capsys.readouterr().err
    assert not (tmp_path / "x.csv").exists()
    with pytest.raises(ValueError, match="translation: must be one of"):
        predict(ckpt, root, "train", tmp_path / "y.csv", translation="pnp", progress=False)
