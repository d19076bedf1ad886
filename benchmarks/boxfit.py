"""Benchmark: how often the box-fitted translation (``training.boxfit``) gives ADD(-S) < 0.1 d, against SITE.

With the GT rotation (so translation alone is measured), the input box of ``predict --gt-boxes``
(``bbox_visib``) and a SITE translation simulated with the regressed depth's relative error
(``--site-depth-error``, default 0.09: SITE's L1 at the protocol's end; 2 px of centre noise), it
prints, per object and over all GT instances with visib_fract >= ``--min-visib``, the share with
ADD(-S) below 0.1 d for SITE alone and for the fit (with the GT rotation: the translation error
alone), and how the fit was made (four edges, three, SITE kept). ``--amodal`` fits ``bbox_obj``
instead (the unoccluded ceiling); ``--rot-error-deg A`` turns each GT rotation by A degrees about a
random axis first (both SITE and the fit then carry that rotation error), to see how right a
predicted rotation must be.

    python benchmarks/boxfit.py DATASET [--split test] [--min-visib 0.1] [--amodal] [--rot-error-deg A]
"""

from __future__ import annotations

import argparse
import collections
import time
from pathlib import Path

import numpy as np
import torch

from datagen.reader import DatasetReader
from eval.metrics import ad
from eval.symmetry import axis_angle_matrix
from training.boxfit import FIT_KINDS, fit_translation_to_box, model_hulls_m
from training.pose import allo_to_ego, ego_to_allo


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data", type=Path)
    p.add_argument("--split", default="test")
    p.add_argument("--min-visib", type=float, default=0.1)
    p.add_argument("--site-depth-error", type=float, default=0.09, help="relative (log) depth error of SITE")
    p.add_argument("--amodal", action="store_true", help="fit bbox_obj (no occlusion) instead of bbox_visib")
    p.add_argument("--rot-error-deg", type=float, default=0.0, help="turn the GT rotation by this much")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    r = DatasetReader(a.data)
    info = r.models_info()
    hulls = model_hulls_m(r, info)
    points_m = {o: r.model_points_mm(o)[::4] * 1e-3 for o in info}  # ADD(-S) on every 4th vertex
    symmetric = {o: any(k.startswith("symmetries") for k in info[o]) for o in info}
    rng = np.random.default_rng(a.seed)
    hits = collections.defaultdict(lambda: np.zeros(2))  # obj -> (site, fit) hits
    count, kinds = collections.Counter(), collections.Counter()
    kind_hits = collections.Counter()
    t0 = time.perf_counter()
    for sid, iid in r.frames(a.split):
        cam = r.camera(a.split, sid, iid)
        K, wh = cam["K"], (cam["width"], cam["height"])
        for g in r.gt(a.split, sid, iid):
            if g["visib_fract"] < a.min_visib or g["px_count_visib"] == 0:
                continue
            o = g["obj_id"]
            R, t = g["T_cam_obj_mm"][:3, :3], g["T_cam_obj_mm"][:3, 3] * 1e-3
            R_allo = ego_to_allo(torch.tensor(R), torch.tensor(t)).numpy()
            if a.rot_error_deg:
                axis = rng.normal(size=3)
                R_allo = axis_angle_matrix(axis / np.linalg.norm(axis), np.radians(a.rot_error_deg)) @ R_allo
            t_site = t * np.exp(rng.normal(0, a.site_depth_error))
            t_site[:2] += rng.normal(0, 2 * t[2] / K[0, 0], 2)
            R_site = allo_to_ego(torch.tensor(R_allo), torch.tensor(t_site)).numpy()
            box = g["bbox_obj"] if a.amodal else g["bbox_visib"]
            t_fit, kind = fit_translation_to_box(R_allo, t_site, box, hulls[o], K, image_wh=wh)
            thr = 0.1 * info[o]["diameter"] * 1e-3
            pts, sym = points_m[o], symmetric[o]
            R_fit = allo_to_ego(torch.tensor(R_allo), torch.tensor(t_fit)).numpy()
            ok = np.array([ad(R_site, t_site, R, t, pts, sym) < thr, ad(R_fit, t_fit, R, t, pts, sym) < thr])
            hits[o] += ok
            count[o] += 1
            kinds[kind] += 1
            kind_hits[kind] += int(ok[1])
    n = sum(count.values())
    dt = (time.perf_counter() - t0) / max(n, 1)
    box = "bbox_obj" if a.amodal else "bbox_visib"
    rot = f"GT rotation turned by {a.rot_error_deg} deg" if a.rot_error_deg else "GT rotation"
    head = f"{a.data} {a.split}: {n} GT instances (visib >= {a.min_visib}), {rot}, {box}"
    print(f"{head}, {dt * 1e3:.0f} ms each")
    print(f"{'obj':>5} {'n':>5} {'SITE':>7} {'fit':>7}")
    for o in sorted(count):
        s, f = hits[o] / count[o]
        print(f"{o:>5} {count[o]:>5} {s:7.3f} {f:7.3f}")
    tot = sum(hits.values()) / max(n, 1)
    print(f"{'all':>5} {n:>5} {tot[0]:7.3f} {tot[1]:7.3f}")
    for k in FIT_KINDS:
        if kinds[k]:
            share, hit = kinds[k] / n, kind_hits[k] / kinds[k]
            print(f"fit by {k}: {share:.3f} of instances, {hit:.3f} of them within 0.1 d")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
