"""Diagnosis: which half of a trained teacher limits its rotation, the geometry maps or Patch-PnP?

The network of a ``pretrain`` checkpoint is frozen and its maps are cached for the ``train`` split
(one DZI draw per instance, no colour augmentation) and the ``test`` split (the test-time ROI); then,
per object and over all crops, it prints ``ad_gt_t`` (ADD(-S) < 0.1 d with the GT translation put
in: the rotation alone) and ADD(-S) for these pose solvers:

  own head        the checkpoint's Patch-PnP on its own maps (what ``predict`` does)
  refit           a fresh Patch-PnP trained alone on the frozen predicted maps (``--steps`` x ``--batch``,
                  Adam 1e-3 cosine, the checkpoint's pose-loss weights)
  refit masked    the same with the predicted xyz and normals multiplied by the predicted mask and
                  the mask as a ninth channel (the background of the maps is never supervised)
  refit GT maps   the same on the GT maps (GT NOCS, normals and visible mask): the learned solver's
                  ceiling at this data size
  PnP GT NOCS     RANSAC-EPnP (OpenCV) on the GT NOCS of the visible mask: the classical solver's ceiling
  PnP pred NOCS   RANSAC-EPnP on the predicted NOCS inside the predicted mask; where it fails (fewer
                  than 6 pixels, no consensus) the own head's pose counts

Train against test separates a generalisation gap from underfitting; own head against refit says
whether the head saw enough samples; refit against refit GT maps and the two PnP rows say whether
the maps or the solver limit the rotation. Scores are per GT crop (GT boxes, ``visib_fract >= 0.1``),
without ``evaluate``'s per-image matching, so with GT boxes they equal its recall up to ties.

    python benchmarks/teacher_probe.py --checkpoint RUN/checkpoints/best.pt --data DIR
        [--splits train test] [--steps 3000] [--batch 32] [--threads 1] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run as a file from anywhere: the repository's packages first

from datagen.reader import DatasetReader  # noqa: E402
from eval.tables import _render  # noqa: E402
from training.data import PoseDataset  # noqa: E402
from training.head_refit import REFIT_MODEL_POINTS, HeadRefit, cache_maps, head_inputs, new_head  # noqa: E402
from training.losses import supervised_losses  # noqa: E402
from training.predict import decode_pose, load_model, pose_errors  # noqa: E402


def probe_maps(model, cfg, obj_ids: list[int], data: Path, split: str, dzi: bool) -> dict:
    """``cache_maps`` of every GT crop of ``split`` (``dzi``: one DZI draw per crop, else the test ROI)."""
    m = cfg.model
    ds = PoseDataset(
        data, split, modality=m.modality, input_res=m.input_size, output_res=m.output_size,
        train=dzi, augment=False, obj_ids=obj_ids, n_model_points=REFIT_MODEL_POINTS,
    )  # fmt: skip
    return cache_maps(model, ds, m.modality)


def refit_head(tr: dict, kind: str, model, cfg, steps: int, batch: int, seed: int = 0):
    """A fresh Patch-PnP (the model's sizes and SITE offsets) trained on the cached train maps."""
    x = head_inputs(tr, kind, cfg.model.use_normals)
    head = new_head(cfg.model, x.shape[1], model.pnp.site_mean, seed)
    refit = HeadRefit(head, x, tr, cfg.loss, steps, batch, lr=1e-3, seed=seed)
    while refit.step < steps:
        refit.train_step()
    return head.eval()


def pnp_ransac(d: dict, nocs: torch.Tensor, mask: torch.Tensor, lo_mm: dict, size_mm: dict, fallback, px=3.0):
    """RANSAC-EPnP per crop on the NOCS inside ``mask`` (> 0.5) at the output pixels' image coordinates.

    Returns R (N, 3, 3), t_m (N, 3) float64 and the number of crops that fell back to ``fallback``.
    """
    import cv2

    R_fb, t_fb = fallback
    Rs, ts, fails = R_fb.clone(), t_fb.clone(), 0
    for i in range(nocs.shape[0]):
        sel = mask[i, 0].numpy() > 0.5
        oid = int(d["obj_id"][i])
        if sel.sum() < 6:
            fails += 1
            continue
        P_m = 1e-3 * (lo_mm[oid][:, None] + nocs[i].numpy()[:, sel] * size_mm[oid][:, None]).T
        W, H = d["image_wh"][i].tolist()
        uv = np.stack([d["coords2d"][i, 0].numpy()[sel] * W, d["coords2d"][i, 1].numpy()[sel] * H], 1)
        ok, rvec, tvec, _ = cv2.solvePnPRansac(
            P_m.astype(np.float64), uv.astype(np.float64), d["K"][i].double().numpy(), None,
            reprojectionError=px, iterationsCount=200, flags=cv2.SOLVEPNP_EPNP,
        )  # fmt: skip
        if not ok:
            fails += 1
            continue
        Rs[i] = torch.from_numpy(cv2.Rodrigues(rvec)[0])
        ts[i] = torch.from_numpy(tvec.reshape(3))
    return Rs, ts, fails


def score(d: dict, R: torch.Tensor, t_m: torch.Tensor, rot6d: torch.Tensor | None = None) -> dict:
    """ad_gt_t and ad (% below 0.1 d) over all crops and per obj_id, and L_R when rot6d is given."""
    thr = 0.1 * d["diameter_m"].double().numpy()
    ok_gt_t = pose_errors(R, d["t_cam_obj_m"].double(), d) < thr
    ok = pose_errors(R, t_m, d) < thr
    oid = d["obj_id"].numpy()
    out = {"ad_gt_t": 100 * ok_gt_t.mean(), "ad": 100 * ok.mean(), "objects": {}}
    for k in sorted(set(oid.tolist())):
        s = oid == k
        out["objects"][k] = {"ad_gt_t": 100 * ok_gt_t[s].mean(), "ad": 100 * ok[s].mean(), "n": int(s.sum())}
    if rot6d is not None:
        out["L_R"] = float(supervised_losses({"rot6d": rot6d, "site": d["p_site"]}, d, False)["rot"].mean())
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--splits", nargs=2, default=("train", "test"), metavar=("TRAIN", "TEST"))
    ap.add_argument("--steps", type=int, default=3000, help="refit steps (default 3000)")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    model, cfg, ck = load_model(a.checkpoint, torch.device("cpu"))
    t0 = time.time()
    tr_split, te_split = a.splits
    splits = {
        "train": probe_maps(model, cfg, ck["obj_ids"], a.data, tr_split, dzi=True),
        "test": probe_maps(model, cfg, ck["obj_ids"], a.data, te_split, dzi=False),
    }
    counts = ", ".join(f"{len(v['obj_id'])} {s}" for s, v in splits.items())
    print(f"cached {counts} crops in {time.time() - t0:.0f} s")
    reader = DatasetReader(a.data)
    infos = reader.models_info()
    names = {o: v["name"] for o, v in reader.objects().items()}
    lo = {o: np.array([infos[o][f"min_{c}"] for c in "xyz"]) for o in ck["obj_ids"]}
    size = {o: np.array([infos[o][f"size_{c}"] for c in "xyz"]) for o in ck["obj_ids"]}

    rows = {}
    for s, d in splits.items():
        out = {"rot6d": d["p_rot6d"], "site": d["p_site"]}
        rows[("own head", s)] = score(d, *decode_pose(out, d), d["p_rot6d"])
    for kind, label in (("pred", "refit"), ("pred_masked", "refit masked"), ("gt", "refit GT maps")):
        t0 = time.time()
        pnp = refit_head(splits["train"], kind, model, cfg, a.steps, a.batch)
        for s, d in splits.items():
            with torch.no_grad():
                rot6d, site = pnp(head_inputs(d, kind, cfg.model.use_normals), d["obj_index"])
            rows[(label, s)] = score(d, *decode_pose({"rot6d": rot6d, "site": site}, d), rot6d)
        print(f"{label}: {time.time() - t0:.0f} s")
    te = splits["test"]
    own = decode_pose({"rot6d": te["p_rot6d"], "site": te["p_site"]}, te)
    for src, label in (("gt", "PnP GT NOCS"), ("pred", "PnP pred NOCS")):
        nocs, mask = (te["nocs"], te["mask_visib"]) if src == "gt" else (te["p_nocs"], te["p_mask"])
        R, t, fails = pnp_ransac(te, nocs, mask, lo, size, own)
        rows[(label, "test")] = score(te, R, t) | {"fallbacks": fails}

    objs = ck["obj_ids"]
    header = ["solver", "split", "L_R", "ad_gt_t", "ADD(-S)", *[f"{names[o]} gt-t/ADD" for o in objs]]
    body = []
    for (label, s), r in rows.items():
        cells = [
            label,
            s,
            "-" if "L_R" not in r else f"{r['L_R']:.3f}",
            f"{r['ad_gt_t']:.1f}",
            f"{r['ad']:.1f}",
        ]
        cells += [f"{r['objects'][o]['ad_gt_t']:.0f}/{r['objects'][o]['ad']:.0f}" for o in objs]
        body.append(cells)
    print(_render(header, body, footer=False))
    fb = rows[("PnP pred NOCS", "test")]["fallbacks"]
    print(f"PnP pred NOCS fell back to the own head for {fb} of {len(te['obj_id'])} test crops")
    if a.json is not None:
        doc = {f"{label} | {s}": r for (label, s), r in rows.items()}
        a.json.write_text(json.dumps(doc, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
