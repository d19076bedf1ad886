"""Benchmark: the teacher's rotation against template matching of its maps (``training.templates``), side
by side, per object, and the same matcher on the ground-truth maps (the solver's ceiling at the
teacher's output resolution).

For every GT instance of the split with visib_fract >= 0.1 (GT boxes, the crops of ``predict``), the
network runs once; its rotation and the template rotation (matched at SITE's translation) are scored
by ``ad_gt_t`` (ADD(-S) < 0.1 d with the GT translation: the rotation alone) and by ADD(-S) with
SITE's translation. ``--maps gt`` matches the dataset's GT normals and visible mask, cropped to the
teacher's output grid (O x O, the targets it is trained on) instead of its predictions; ``--gate``
also prints the rule "template where its score is at least TAU, else the network's" for each TAU (pick
it on ``val``, report it on ``test``). Prints the template / network ratio of the mean ``ad_gt_t``.

    python benchmarks/templates.py --checkpoint RUN/checkpoints/best.pt --data DIR [--split test]
        [--maps pred|gt] [--views 300,36] [--gate 0.3,0.4,0.5,0.6]
"""

from __future__ import annotations

import argparse
import collections
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from training import data as tdata  # noqa: E402
from training.modalities import assemble_inputs  # noqa: E402
from training.predict import (  # noqa: E402
    decode_pose,
    load_model,
    pose_errors,
    roi_maps,
    template_banks,
    template_rot6d,
)
from training.templates import DEFAULT_VIEWS  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True, type=Path)
    p.add_argument("--data", required=True, type=Path)
    p.add_argument("--split", default="test")
    p.add_argument("--maps", default="pred", choices=["pred", "gt"])
    views = ",".join(map(str, DEFAULT_VIEWS))
    p.add_argument("--views", default=views, help="view directions,in-plane angles")
    p.add_argument("--gate", default="", help="comma-separated score thresholds TAU")
    p.add_argument("--batch-size", type=int, default=16)
    a = p.parse_args()
    views = tuple(int(v) for v in a.views.split(","))
    taus = [float(x) for x in a.gate.split(",") if x]

    model, cfg, ckpt = load_model(a.checkpoint, torch.device("cpu"))
    m = cfg.model
    obj_ids = [int(o) for o in ckpt["obj_ids"]]
    ds = tdata.PoseDataset(
        a.data,
        a.split,
        modality=m.modality,
        input_res=m.input_size,
        output_res=m.output_size,
        train=False,
        boxes="gt",
        obj_ids=obj_ids,
    )
    loader = tdata.build_loader(ds, a.batch_size, shuffle=False, seed=0, epoch=0, num_workers=0)
    t0 = time.perf_counter()
    banks = template_banks(a.data, obj_ids, views, progress=False)
    t_bank = time.perf_counter() - t0
    rows = collections.defaultdict(list)  # obj -> [(net_gt_t, tpl_gt_t, net_site, tpl_site, score)]
    t_match = 0.0
    with torch.no_grad():
        for raw in loader:
            batch = assemble_inputs(raw, m.modality, torch.device("cpu"))
            out = model(batch, batch["coords2d"], batch["obj_index"], batch["extent_m"])
            R_net, t_site = decode_pose(out, batch)
            maps = roi_maps(
                out if a.maps == "pred" else {"normals": batch["normals"], "mask": batch["mask_visib"]}
            )
            t1 = time.perf_counter()
            rot6d, score = template_rot6d(maps, batch, t_site, banks, return_scores=True)
            t_match += time.perf_counter() - t1
            R_tpl, _ = decode_pose({**out, "rot6d": rot6d}, batch)
            thr = 0.1 * batch["diameter_m"].double().numpy()
            t_gt = batch["t_cam_obj_m"].double()
            poses = ((R_net, t_gt), (R_tpl, t_gt), (R_net, t_site), (R_tpl, t_site))
            ok = [pose_errors(R, t, batch) < thr for R, t in poses]
            for i, oid in enumerate(batch["obj_id"].tolist()):
                rows[oid].append([float(o[i]) for o in ok] + [float(score[i])])

    names = {int(k): v["name"] for k, v in ds.reader.objects().items()}
    cols = ["ad_gt_t net", "ad_gt_t tpl", "ADD(-S) net", "ADD(-S) tpl"] + [f"gt_t gate {t}" for t in taus]
    print(f"{a.checkpoint} on {a.data}/{a.split}, maps: {a.maps}, bank {views[0]} x {views[1]} views")
    print(f"{'object':<12}{'n':>5}" + "".join(f"{c:>15}" for c in cols) + f"{'score med':>11}")
    means = []
    for oid in sorted(rows):
        r = np.asarray(rows[oid])
        vals = [100 * r[:, k].mean() for k in range(4)]
        vals += [100 * np.where(r[:, 4] >= tau, r[:, 1], r[:, 0]).mean() for tau in taus]
        means.append(vals)
        label = f"{names.get(oid, oid)} ({oid})"
        cells = "".join(f"{v:>15.1f}" for v in vals)
        print(f"{label:<12}{len(r):>5}{cells}{np.median(r[:, 4]):>11.3f}")
    mean = np.mean(means, axis=0)
    n = sum(len(v) for v in rows.values())
    print(f"{'mean':<12}{n:>5}" + "".join(f"{v:>15.1f}" for v in mean))
    print(f"ratio template / network, mean ad_gt_t: {mean[1] / max(mean[0], 1e-9):.2f}")
    per_crop_ms = 1e3 * t_match / max(n, 1)
    print(f"bank {t_bank:.1f} s for {len(banks)} objects; matching {per_crop_ms:.1f} ms per crop")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
