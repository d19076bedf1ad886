"""Benchmark: does L_physics point the right way? For every test instance with visib_fract >= 0.5, the
S2P3 physics loss of normals rendered at the GT pose against 4 fixed-seed perturbations of it -- 2
rotations of 5 deg about a random axis (perpendicular to the symmetry axis for objects with a
continuous symmetry) and 2 translations of 10 mm along a random direction. Prints, per object and
perturbation type, the share of (instance, perturbation) pairs whose L_physics at the GT pose is lower
(target >= 90 %).

The loss is the one ``polar6d finetune`` minimises (``training.selfsup.physics_dop``) on the pixels it
would use: rendered-interior pixels of the pose's own render, inside the instance's visible mask (the
teacher's mask in fine-tuning), with signal; the measured DoLP comes from ``--source`` (raw: the sensor
mosaics, as captures give it).

    python benchmarks/physics_direction.py DATA [--split test] [--source raw] [--roi 64]
        [--pixels own|keep|gt|visible|common] [--erode N] [--miss-penalty rho|X]
        [--term dolp|aolp|dolp-oracle|linpol-oracle]
        [--dolp measured|model|shuffled|zenith-mean|debiased] [--max-instances N] [--json OUT]

``--pixels`` separates what decides the comparison: ``own`` is the specified loss; ``keep`` is the
pose's rendered interior wherever no other instance of the frame is in front (the background inside
the render counts too); ``common`` keeps only pixels every pose's render covers, so the normals alone
decide; ``visible`` uses one fixed set for all poses and charges pixels a pose's render misses (a
coverage term, not physics). ``--term aolp`` scores the optional AoLP term
(``training.selfsup.physics_aolp``: the DoLP-weighted pi-periodic distance to the nearer of the
diffuse and specular AoLP) on the same pixels instead of L_physics.

``--dolp`` separates what in the measured DoLP misleads the loss, by replacing it on the object's
pixels (the GT pose's rendered interior inside the visible mask; ``replace_dolp``): ``model``, the
diffuse model rho_d of the GT pose's normals (no noise, no deviation from the model: the check that
the comparison itself works); ``shuffled``, rho_d plus the instance's measured residuals rho - rho_d
permuted over its pixels (noise of the measured size, no systematic or spatial structure);
``zenith-mean``, the object's mean measured DoLP at the pixel's zenith angle (6 deg bins over all its
instances: the model's systematic deviation alone, no noise); ``debiased``, rho_d plus the measured
DoLP minus that mean (the measured residuals with their spatial structure, the systematic deviation
removed).

The two oracle terms ask whether any model of the DoLP as a function of the zenith angle could do
better than the pure rho_d / rho_s pair with the prior eta. Each object's curve is fitted to the very
instances it is scored on (their GT poses' object pixels, 6 deg zenith bins), so it is an optimistic
bound, not a loss ``finetune`` has: ``dolp-oracle`` predicts the object's mean measured DoLP at each
pixel's zenith (per-pixel error |rho - c(theta)|); ``linpol-oracle`` predicts the linear polarisation
c(theta) (cos 2 phi_d, sin 2 phi_d), c the mean of rho cos 2(phi - phi_d) (``linpol_along``: positive
polarised as diffuse reflection, negative as specular), so any mixture of the two lobes that depends on
the zenith is inside it, the measured AoLP included (error: the distance of (rho cos 2 phi, rho sin 2
phi) to the prediction).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from polarimetry.frames import angles_from_normal, frames_for
from training.crops import warp_nearest
from training.data import PoseDataset, build_loader
from training.diffrender import DiffRenderer
from training.finetune import load_render_mesh
from training.modalities import assemble_inputs
from training.selfsup import (
    masked_mean,
    measured_aolp,
    measured_dolp,
    physics_aolp,
    physics_dop,
    physics_dop_error,
    predicted_polarisation,
)

KINDS = ("rot5deg", "trans10mm")
DOLP_KINDS = ("measured", "model", "shuffled", "zenith-mean", "debiased")
ORACLE_TERMS = ("dolp-oracle", "linpol-oracle")
ZENITH_BIN_DEG = 6.0


def _rotation(axis: np.ndarray, deg: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = math.radians(deg)
    return np.eye(3) + math.sin(t) * K + (1 - math.cos(t)) * K @ K


def perturbations(R: np.ndarray, sym_axis_obj: np.ndarray | None, rng: np.random.Generator):
    """The 4 perturbed poses of one instance as (kind, R', dt_m): 2 x 5 deg, 2 x 10 mm."""
    out = []
    for _ in range(2):
        axis = rng.normal(size=3)
        if sym_axis_obj is not None:  # a turn about the symmetry axis changes nothing the camera sees
            s = R @ sym_axis_obj
            axis = axis - (axis @ s) * s
        out.append(("rot5deg", _rotation(axis, 5.0) @ R, np.zeros(3)))
    for _ in range(2):
        d = rng.normal(size=3)
        out.append(("trans10mm", R, 0.01 * d / np.linalg.norm(d)))
    return out


def zenith_bins(normals_cam: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Zenith angle of each pixel's normal to its ray, in ``ZENITH_BIN_DEG`` bins (docs/conventions.md:
    theta = arccos(-n . d)). Shape: normals_cam (H, W, 3), K (3, 3) -> (H, W) int64 in [0, 90 / bin)."""
    H, W = normals_cam.shape[:2]
    cos_t, _, _ = angles_from_normal(normals_cam, frames_for(K, H, W, normals_cam.dtype, normals_cam.device))
    theta = torch.rad2deg(torch.arccos(cos_t.clamp(-1.0, 1.0)))
    return (theta / ZENITH_BIN_DEG).long().clamp(0, int(90 / ZENITH_BIN_DEG) - 1)


def replace_dolp(
    kind: str,
    rho: torch.Tensor,
    rho_d: torch.Tensor,
    inside: torch.Tensor,
    zbin: torch.Tensor,
    zenith_mean: torch.Tensor,
    gen: torch.Generator,
) -> torch.Tensor:
    """The measured DoLP with its object pixels replaced as ``--dolp kind`` says (module docstring);
    pixels outside ``inside`` keep the measured value.

    Shape: rho, rho_d (the GT pose's diffuse model), zbin (H, W), inside (H, W) bool, zenith_mean (Z,)
    (the object's mean measured DoLP per zenith bin) -> (H, W).
    """
    if kind == "measured":
        return rho
    if kind == "model":
        new = rho_d
    elif kind == "shuffled":
        resid = (rho - rho_d)[inside]
        new = rho_d.clone()
        new[inside] = rho_d[inside] + resid[torch.randperm(len(resid), generator=gen)]
    elif kind == "zenith-mean":
        new = zenith_mean[zbin]
    elif kind == "debiased":
        new = rho_d + rho - zenith_mean[zbin]
    else:
        raise ValueError(f"--dolp: expected one of {DOLP_KINDS}, got {kind!r}")
    return torch.where(inside, new.to(rho.dtype), rho)


def _other_instances(ds, b: dict, i: int, res: int) -> torch.Tensor:
    """Pixels of crop i that another GT instance of its frame covers (their visible masks), the
    stand-in for the other detections' teacher masks that ``finetune`` pastes. -> (res, res) bool."""
    sid, iid, gid = int(b["scene_id"][i]), int(b["im_id"][i]), int(b["gt_id"][i])
    center, size = b["roi_center_px"][i].double().numpy(), float(b["roi_size_px"][i])
    m = np.zeros((res, res), bool)
    for j in range(len(ds.reader.gt(ds.split, sid, iid))):
        if j != gid:
            m |= warp_nearest(ds.reader.mask_visib(ds.split, sid, iid, j), center, size, res) > 0
    return torch.from_numpy(m)


def _term(term: str, phi, rho, normals_cam, K, eta, use) -> torch.Tensor:
    """Per pose: L_physics (``dolp``) or the AoLP term (``aolp``) over ``use``. Shape: -> (n,)."""
    if term == "aolp":
        return physics_aolp(phi, rho, normals_cam, K, eta, use)
    return physics_dop(rho, normals_cam, K, eta, use)


def _instances(a, ds, renderers, infos, rng):
    """Per test instance: the GT pose and its 4 perturbations rendered, and the crop's measurements.

    Yields dicts: oid, kinds (4,), out (``CropRender`` of the 5 poses), K (5, 3, 3), eta, rho, phi,
    valid (the visible mask with signal), region (the pixels ``--pixels`` lets a pose use), all (R, R).
    """
    done = 0
    for raw in build_loader(ds, 8, shuffle=False, seed=0, epoch=0):
        if a.max_instances and done >= a.max_instances:
            return
        done += len(raw["obj_id"])
        b = assemble_inputs(raw, "polrgb+phyn", "cpu", with_priors=False)
        for i in range(len(b["obj_id"])):
            oid = int(b["obj_id"][i])
            R = b["R_cam_obj"][i].double().numpy()
            t = b["t_cam_obj_m"][i].double().numpy()
            cont = infos[oid].get("symmetries_continuous") or []
            sym_axis = np.asarray(cont[0]["axis"], float) if cont else None
            poses = [("gt", R, np.zeros(3)), *perturbations(R, sym_axis, rng)]
            Rs = torch.tensor(np.stack([p[1] for p in poses]), dtype=torch.float32)
            ts = torch.tensor(np.stack([t + p[2] for p in poses]) * 1e3, dtype=torch.float32)
            K = b["K_crop"][i : i + 1].expand(len(poses), 3, 3)
            out = renderers[oid].render(Rs, ts, K, (a.roi, a.roi), seed=0)
            visible = F.interpolate(b["mask_visib"][i : i + 1], size=(a.roi, a.roi), mode="nearest")[0, 0] > 0
            signal = b["valid_in"][i, 0] > 0
            valid = visible & signal
            if a.erode:  # keep pixels whose (2 erode + 1)^2 neighbourhood is all valid
                k = 2 * a.erode + 1
                valid = F.max_pool2d((~valid).float()[None, None], k, stride=1, padding=a.erode)[0, 0] == 0
            region = ~_other_instances(ds, b, i, a.roi) & signal if a.pixels == "keep" else valid
            yield {
                "oid": oid,
                "kinds": [p[0] for p in poses[1:]],
                "out": out,
                "K": K,
                "eta": float(b["prior_eta"][i]),
                "rho": measured_dolp(b["stokes"][i : i + 1], a.smooth)[0],
                "phi": measured_aolp(b["aolp"][i : i + 1])[0],  # what finetune reads
                "valid": valid,
                "region": region,
            }


def _object_pixels(rec: dict):
    """The GT pose's rho_d and diffuse AoLP, its object pixels (rendered interior, visible,
    model-valid) and zenith bins. -> 4 x (R, R)."""
    out = rec["out"]
    pred, ok = predicted_polarisation(out.normals_cam[:1], rec["K"][:1], rec["eta"])
    inside = out.interior[0] & rec["valid"] & ok[0]
    return pred.rho_d[0], pred.aolp_d[0], inside, zenith_bins(out.normals_cam[0], rec["K"][0])


def linpol_along(rho: torch.Tensor, phi: torch.Tensor, aolp_d: torch.Tensor) -> torch.Tensor:
    """The measured linear polarisation projected on the diffuse orientation: rho cos 2(phi - phi_d),
    positive where it is polarised as diffuse reflection, negative as specular (phi_s = phi_d + pi/2).
    Shape: all (...) -> (...)."""
    return rho * torch.cos(2.0 * (phi - aolp_d))


def _zenith_means(recs: list[dict], value: str = "dolp") -> dict[int, torch.Tensor]:
    """Each object's mean per zenith bin over its instances' object pixels of the measured DoLP
    (``value="dolp"``) or of ``linpol_along`` the GT pose's diffuse AoLP (``"linpol"``). -> {oid: (Z,)}."""
    Z = int(90 / ZENITH_BIN_DEG)
    sums: dict[int, torch.Tensor] = {}
    for r in recs:
        _, aolp_d, inside, zb = _object_pixels(r)
        v = r["rho"] if value == "dolp" else linpol_along(r["rho"], r["phi"], aolp_d)
        acc = sums.setdefault(r["oid"], torch.zeros(2, Z, dtype=torch.float64))
        acc[0].index_add_(0, zb[inside], v[inside].double())
        acc[1].index_add_(0, zb[inside], torch.ones(int(inside.sum()), dtype=torch.float64))
    return {o: (acc[0] / acc[1].clamp_min(1)).float() for o, acc in sums.items()}


def oracle_error(term: str, rho, phi, aolp_d, curve_px) -> torch.Tensor:
    """Per pixel error of an oracle term (``ORACLE_TERMS``; the module docstring), given the object's
    curve read at each pixel's zenith bin: ``dolp-oracle`` |rho - c|; ``linpol-oracle`` the distance
    of the measured (rho cos 2phi, rho sin 2phi) to c (cos 2phi_d, sin 2phi_d).
    Shape: all (...) -> (...)."""
    if term == "dolp-oracle":
        return (rho - curve_px).abs()
    dq = rho * torch.cos(2.0 * phi) - curve_px * torch.cos(2.0 * aolp_d)
    du = rho * torch.sin(2.0 * phi) - curve_px * torch.sin(2.0 * aolp_d)
    return torch.sqrt(dq * dq + du * du)


def _oracle_term(a, rec: dict, rho, phi, use, curve: torch.Tensor) -> torch.Tensor:
    """Per pose: the oracle term over ``use`` (and where the model is valid). -> (n,)."""
    out, K = rec["out"], rec["K"]
    pred, ok = predicted_polarisation(out.normals_cam, K, rec["eta"])
    zb = torch.stack([zenith_bins(out.normals_cam[k], K[k]) for k in range(K.shape[0])])
    return masked_mean(oracle_error(a.term, rho, phi, pred.aolp_d, curve[zb]), use & ok)


def _losses(a, rec: dict, rho: torch.Tensor, curve: torch.Tensor | None = None) -> torch.Tensor:
    """The term of each of the 5 poses over the pixels ``--pixels`` gives it (``curve``: the object's
    oracle curve, for ``ORACLE_TERMS``). -> (5,)."""
    out, K, eta = rec["out"], rec["K"], rec["eta"]
    n, R = K.shape[0], a.roi
    rho = rho.expand(n, R, R)
    phi = rec["phi"].expand(n, R, R)
    valid = rec["valid"]
    if a.pixels == "visible":
        err, ok = physics_dop_error(rho, out.normals_cam, K, eta)
        penalty = rho if a.miss_penalty == "rho" else torch.full_like(rho, float(a.miss_penalty))
        err = torch.where(out.interior & ok, err, penalty)
        return masked_mean(err, valid.expand_as(err))
    if a.pixels == "common":
        use = out.interior.all(0, keepdim=True).expand_as(out.interior) & valid
    else:
        interior = out.interior[:1].expand_as(out.interior) if a.pixels == "gt" else out.interior
        use = interior & rec["region"]
    if a.term in ORACLE_TERMS:
        return _oracle_term(a, rec, rho, phi, use, curve)
    return _term(a.term, phi, rho, out.normals_cam, K, eta, use)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--split", default="test")
    ap.add_argument("--source", default="raw", choices=["pol", "raw"])
    ap.add_argument("--roi", type=int, default=64, help="crop side (the student's input size)")
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument(
        "--pixels",
        default="own",
        choices=["own", "keep", "gt", "visible", "common"],
        help="own: each pose's own rendered interior inside the visible mask (what fine-tuning sees); "
        "keep: each pose's rendered interior where no other instance is in front; gt: the GT pose's, for "
        "all; visible: the instance's visible mask for all, a pixel the pose's render misses costing "
        "--miss-penalty; common: the pixels every pose's render covers (the normals alone decide)",
    )
    ap.add_argument(
        "--miss-penalty",
        default="rho",
        help="with --pixels visible: error of a visible pixel the render misses: 'rho' (an unpolarised "
        "prediction, |rho - 0|) or a number",
    )
    ap.add_argument(
        "--term",
        default="dolp",
        choices=["dolp", "aolp", *ORACLE_TERMS],
        help="dolp: L_physics; aolp: the AoLP term; dolp-oracle / linpol-oracle: the object's measured "
        "curve per zenith bin as the model (module docstring)",
    )
    ap.add_argument(
        "--dolp", default="measured", choices=DOLP_KINDS, help="replace the measured DoLP (module docstring)"
    )
    ap.add_argument("--erode", type=int, default=0, help="shrink the visible mask by N pixels first")
    ap.add_argument("--max-instances", type=int, default=0, help="stop after this many (0 = all)")
    ap.add_argument("--smooth", type=int, default=1, help="average the Stokes over N x N before the DoLP")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    if a.term == "aolp" and a.pixels == "visible":
        ap.error("--term aolp: --pixels visible charges misses in DoLP units; use own, keep, gt or common")
    if a.term in ORACLE_TERMS and (a.pixels == "visible" or a.dolp != "measured"):
        ap.error(f"--term {a.term}: the oracle curve is fitted to the measured DoLP; use --dolp measured and "
                 "--pixels own, keep, gt or common")  # fmt: skip
    if a.erode and a.pixels == "keep":
        ap.error("--erode shrinks the visible mask, which --pixels keep does not use")
    if a.threads:
        torch.set_num_threads(a.threads)
    t0 = time.perf_counter()
    ds = PoseDataset(a.data, a.split, input_res=a.roi, output_res=a.roi, train=False, min_visib_fract=0.5,
                     source=a.source)  # fmt: skip
    infos, names = ds.models_info, {o: v["name"] for o, v in ds.reader.objects().items()}
    renderers = {o: DiffRenderer(*load_render_mesh(a.data, o), spp=a.spp) for o in ds.obj_ids}
    recs = list(_instances(a, ds, renderers, infos, np.random.default_rng(0)))
    if a.term in ORACLE_TERMS:  # the curve each object is scored against
        means = _zenith_means(recs, "dolp" if a.term == "dolp-oracle" else "linpol")
    else:  # the per-zenith mean that --dolp zenith-mean / debiased put in
        means = _zenith_means(recs) if a.dolp in ("zenith-mean", "debiased") else {}
    gen = torch.Generator().manual_seed(0)
    wins: dict[tuple[str, str], list[bool]] = {}
    for r in recs:
        rho = r["rho"]
        if a.dolp != "measured":
            rho_d, _, inside, zb = _object_pixels(r)
            rho = replace_dolp(a.dolp, rho, rho_d, inside, zb, means.get(r["oid"]), gen)
        L = _losses(a, r, rho, means.get(r["oid"]))
        for kind, l in zip(r["kinds"], L[1:].tolist(), strict=True):
            wins.setdefault((names[r["oid"]], kind), []).append(float(L[0]) < l)
    done = len(recs)
    rows = {}
    label = {"dolp": "L_physics", "aolp": "the AoLP term"}.get(a.term, f"the {a.term} term")
    print(f"{label} at the GT pose lower than perturbed ({a.data}, {a.split}, source {a.source}, "
          f"visib_fract >= 0.5, {done} of {len(ds)} instances, pixels {a.pixels}, DoLP {a.dolp}, "
          f"smooth {a.smooth}, {time.perf_counter() - t0:.0f} s)")  # fmt: skip
    print(f"  {'object':10s} {'rot 5 deg':>14s} {'trans 10 mm':>14s}")
    for name in sorted({k[0] for k in wins}):
        cells = []
        for kind in KINDS:
            w = wins.get((name, kind), [])
            rows.setdefault(name, {})[kind] = {
                "pairs": len(w),
                "lower_at_gt": float(np.mean(w)) if w else None,
            }
            cells.append(f"{100 * np.mean(w):5.1f} % of {len(w):3d}" if w else "-")
        print(f"  {name:10s} {cells[0]:>14s} {cells[1]:>14s}")
    allw = [x for w in wins.values() for x in w]
    share = float(np.mean(allw)) if allw else float("nan")
    print(f"  all pairs: {100 * share:.1f} % of {len(allw)} (target >= 90 %)")
    if a.json:
        settings = {k: getattr(a, k) for k in ("source", "pixels", "term", "dolp", "roi", "smooth", "erode")}
        doc = {"objects": rows, "all": share, "pairs": len(allw), "settings": settings}
        a.json.write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
