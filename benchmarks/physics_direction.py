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
        [--pixels own|gt|visible|common] [--erode N] [--miss-penalty rho|X] [--term dolp|aolp]
        [--max-instances N] [--json OUT]

``--pixels`` separates what decides the comparison: ``own`` is the specified loss; ``common`` keeps
only pixels every pose's render covers, so the normals alone decide; ``visible`` uses one fixed set
for all poses and charges pixels a pose's render misses (a coverage term, not physics). ``--term aolp``
scores the optional AoLP term (``training.selfsup.physics_aolp``: the DoLP-weighted pi-periodic
distance to the nearer of the diffuse and specular AoLP) on the same pixels instead of L_physics.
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

from training.data import PoseDataset, build_loader
from training.diffrender import DiffRenderer
from training.finetune import load_render_mesh
from training.modalities import assemble_inputs
from training.selfsup import measured_aolp, measured_dolp, physics_aolp, physics_dop, physics_dop_error

KINDS = ("rot5deg", "trans10mm")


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


def _term(term: str, phi, rho, normals_cam, K, eta, use) -> torch.Tensor:
    """Per pose: L_physics (``dolp``) or the AoLP term (``aolp``) over ``use``. Shape: -> (n,)."""
    if term == "aolp":
        return physics_aolp(phi, rho, normals_cam, K, eta, use)
    return physics_dop(rho, normals_cam, K, eta, use)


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
        choices=["own", "gt", "visible", "common"],
        help="own: each pose's own rendered interior (what fine-tuning sees); gt: the GT pose's, for all; "
        "visible: the instance's visible mask for all, a pixel the pose's render misses costing "
        "--miss-penalty; common: the pixels every pose's render covers (the normals alone decide)",
    )
    ap.add_argument(
        "--miss-penalty",
        default="rho",
        help="with --pixels visible: error of a visible pixel the render misses: 'rho' (an unpolarised "
        "prediction, |rho - 0|) or a number",
    )
    ap.add_argument(
        "--term", default="dolp", choices=["dolp", "aolp"], help="dolp: L_physics; aolp: the AoLP term"
    )
    ap.add_argument("--erode", type=int, default=0, help="shrink the visible mask by N pixels first")
    ap.add_argument("--max-instances", type=int, default=0, help="stop after this many (0 = all)")
    ap.add_argument("--smooth", type=int, default=1, help="average the Stokes over N x N before the DoLP")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    if a.term == "aolp" and a.pixels == "visible":
        ap.error("--term aolp: --pixels visible charges misses in DoLP units; use own, gt or common")
    if a.threads:
        torch.set_num_threads(a.threads)
    t0 = time.perf_counter()
    ds = PoseDataset(a.data, a.split, input_res=a.roi, output_res=a.roi, train=False, min_visib_fract=0.5,
                     source=a.source)  # fmt: skip
    infos, names = ds.models_info, {o: v["name"] for o, v in ds.reader.objects().items()}
    renderers = {o: DiffRenderer(*load_render_mesh(a.data, o), spp=a.spp) for o in ds.obj_ids}
    rng = np.random.default_rng(0)
    wins: dict[tuple[str, str], list[bool]] = {}
    done = 0
    for raw in build_loader(ds, 8, shuffle=False, seed=0, epoch=0):
        if a.max_instances and done >= a.max_instances:
            break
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
            n = len(poses)
            K = b["K_crop"][i : i + 1].expand(n, 3, 3)
            out = renderers[oid].render(Rs, ts, K, (a.roi, a.roi), seed=0)
            visible = F.interpolate(b["mask_visib"][i : i + 1], size=(a.roi, a.roi), mode="nearest")[0, 0] > 0
            rho = measured_dolp(b["stokes"][i : i + 1], a.smooth)[0].expand(n, a.roi, a.roi)
            phi = measured_aolp(b["aolp"][i : i + 1])[0].expand(n, a.roi, a.roi)  # what finetune reads
            eta = float(b["prior_eta"][i])
            maps = (phi, rho, out.normals_cam, K, eta)
            valid = visible & (b["valid_in"][i, 0] > 0)
            if a.erode:  # keep pixels whose (2 erode + 1)^2 neighbourhood is all valid
                k = 2 * a.erode + 1
                valid = F.max_pool2d((~valid).float()[None, None], k, stride=1, padding=a.erode)[0, 0] == 0
            if a.pixels == "visible":
                err, ok = physics_dop_error(rho, out.normals_cam, K, float(b["prior_eta"][i]))
                penalty = rho if a.miss_penalty == "rho" else torch.full_like(rho, float(a.miss_penalty))
                err = torch.where(out.interior & ok, err, penalty)
                L = (err * valid).flatten(1).sum(1) / valid.sum().clamp_min(1)
            elif a.pixels == "common":
                common = out.interior.all(0, keepdim=True).expand_as(out.interior)
                L = _term(a.term, *maps, common & valid)
            else:
                interior = out.interior if a.pixels == "own" else out.interior[:1].expand_as(out.interior)
                L = _term(a.term, *maps, interior & valid)
            for (kind, _, _), l in zip(poses[1:], L[1:].tolist(), strict=True):
                wins.setdefault((names[oid], kind), []).append(float(L[0]) < l)
    rows = {}
    label = "L_physics" if a.term == "dolp" else "the AoLP term"
    print(f"{label} at the GT pose lower than perturbed ({a.data}, {a.split}, source {a.source}, "
          f"visib_fract >= 0.5, {done} of {len(ds)} instances, pixels {a.pixels}, smooth {a.smooth}, "
          f"{time.perf_counter() - t0:.0f} s)")  # fmt: skip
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
        a.json.write_text(json.dumps({"objects": rows, "all": share, "pairs": len(allw)}, indent=2) + "\n")


if __name__ == "__main__":
    main()
