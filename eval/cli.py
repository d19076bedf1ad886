"""``polar6d evaluate``: score a BOP results CSV on any BOP dataset (ADD, ADD-S, ADD(-S), ADD(-S) with
the GT translation, AUC, re, te, and with ``--roi`` the normal-angle metrics and mask IoU of the
predicted ROI maps). ``--min-visib F`` scores only GT instances with visib_fract >= F.

Needs only DATA/models (PLY in mm + models_info.json [+ objects.json for names]) and
DATA/SPLIT/*/scene_gt.json; ``--roi`` also reads normal/ and mask_visib/. Prints per-object tables;
``--json`` writes the numbers (percentages unrounded, NaN as null), ``--plots`` a folder of PNGs.
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, type=Path, help="dataset root (BOP layout)")
    parser.add_argument("--split", default="test", help="split folder to score against (default: test)")
    parser.add_argument("--results", required=True, type=Path, help="BOP results CSV (R row-major, t in mm)")
    parser.add_argument("--json", type=Path, default=None, help="write the scores to this JSON file")
    parser.add_argument(
        "--roi",
        nargs="?",
        const="auto",
        default=None,
        help="ROI npz with predicted normals / masks, row-aligned with the CSV "
        "(no value: {csv_stem}_roi.npz beside the CSV); adds normal-angle metrics and mask IoU",
    )
    parser.add_argument(
        "--plots", type=Path, default=None, help="write error histograms and recall bars here"
    )
    parser.add_argument(
        "--threshold", type=float, default=0.1, help="recall threshold as a fraction of the diameter (0.1)"
    )
    parser.add_argument(
        "--auc-max-mm",
        type=float,
        default=100.0,
        help="upper end of the ADD(-S) threshold range of the AUC in mm (100 = PoseCNN's 10 cm)",
    )
    parser.add_argument(
        "--symmetric",
        default=None,
        help="comma-separated obj_ids scored with ADD-S in ADD(-S) (default: objects whose models_info "
        "lists symmetries_discrete / symmetries_continuous; '' = none)",
    )
    parser.add_argument(
        "--min-visib",
        type=float,
        default=0.0,
        metavar="F",
        help="count only GT instances with visib_fract >= F (scene_gt_info.json); the others are neither "
        "hits nor misses and estimates matched to them are dropped (default 0: all instances)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def _json_safe(x):
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    return x


def _parse_ids(text: str | None) -> set[int] | None:
    from polar6d.cli import UserError

    if text is None:
        return None
    try:
        return {int(s) for s in text.split(",") if s.strip()}
    except ValueError:
        raise UserError(f"--symmetric: expected comma-separated integers, got {text!r}") from None


def _write_plots(result, threshold: float, tmp_dir: Path) -> list[Path]:
    from .plots import plot_error_histograms, plot_recall_bars

    labels = {o: f"{m.name}" if m.name == str(o) else f"{m.name} ({o})" for o, m in result.objects.items()}
    ad_norm, re_deg, te_mm = {}, {}, {}
    for obj_id, obj in result.objects.items():
        insts = [r for r in result.instances if r.gt.obj_id == obj_id]
        if not insts:
            continue
        lab = labels[obj_id]
        ad_norm[lab] = {"ADD(-S) / diameter": np.array([r.errors_mm["ad"] for r in insts]) / obj.diameter_mm}
        re_deg[lab] = {
            "rotation error (deg)": np.array([r.re_deg if r.est_index >= 0 else np.inf for r in insts])
        }
        te_mm[lab] = {
            "translation error (mm)": np.array([r.te_mm if r.est_index >= 0 else np.inf for r in insts])
        }
    return [
        plot_error_histograms(ad_norm, tmp_dir / "error_hist_ad.png", dict.fromkeys(ad_norm, threshold)),
        plot_error_histograms(re_deg, tmp_dir / "error_hist_re.png"),
        plot_error_histograms(te_mm, tmp_dir / "error_hist_te.png"),
        plot_recall_bars(result.summary, tmp_dir / "recall.png"),
    ]


def run(args: argparse.Namespace) -> int:
    from datagen.layout import write_json
    from polar6d.cli import UserError

    from .evaluate import evaluate_normals, evaluate_poses
    from .results import check_roi_alignment, read_bop_results, read_roi_npz, roi_npz_path
    from .tables import normals_table, pose_table

    if not (math.isfinite(args.threshold) and args.threshold > 0):
        raise UserError(f"--threshold must be a positive number, got {args.threshold}")
    if not (math.isfinite(args.auc_max_mm) and args.auc_max_mm > 0):
        raise UserError(f"--auc-max-mm must be a positive number, got {args.auc_max_mm}")
    if not (math.isfinite(args.min_visib) and 0 <= args.min_visib <= 1):
        raise UserError(f"--min-visib must be a fraction in [0, 1], got {args.min_visib}")
    symmetric = _parse_ids(args.symmetric)
    progress = not args.no_progress
    estimates = read_bop_results(args.results)
    roi = None
    if args.roi is not None:
        roi_path = roi_npz_path(args.results) if args.roi == "auto" else Path(args.roi)
        roi = read_roi_npz(roi_path)
        check_roi_alignment(roi, estimates, roi_path, args.results)
    result = evaluate_poses(
        args.data,
        args.split,
        estimates,
        threshold=args.threshold,
        auc_max_mm=args.auc_max_mm,
        symmetric_ids=symmetric,
        source=str(args.results),
        progress=progress,
        min_visib=args.min_visib,
    )
    if roi is not None:
        evaluate_normals(args.data, args.split, result, roi, progress=progress)

    if result.n_est_ignored:
        print(
            f"polar6d evaluate: warning: {result.n_est_ignored} of {len(estimates)} estimates are on images "
            f"without ground truth in split '{args.split}' (ignored)",
            file=sys.stderr,
        )
    visib = ""
    if args.min_visib > 0:
        n_ex = result.summary["settings"]["n_gt_excluded"]
        visib = f", GT instances with visib_fract >= {args.min_visib:g} ({n_ex} excluded)"
    print(f"{args.results} on {args.data}/{args.split}: recall at {args.threshold:g} x diameter (%){visib}")
    print("gt-t ADD(-S): with the GT translation substituted; re / te over matched instances (med = median)")
    print(pose_table(result.summary, args.threshold))
    if roi is not None:
        print("\nnormal angles inside the GT visible mask of each matched ROI")
        print(normals_table(result.summary))

    # outputs last, plots staged in a temporary folder so a failure leaves nothing half-written
    staged: list[Path] = []
    tmp_dir = None
    try:
        if args.plots is not None:
            args.plots.mkdir(parents=True, exist_ok=True)
            tmp_dir = Path(tempfile.mkdtemp(prefix=".plots.", dir=args.plots))
            staged = _write_plots(result, args.threshold, tmp_dir)
        if args.json is not None:
            write_json(args.json, _json_safe(result.summary))
        for p in staged:
            p.replace(args.plots / p.name)
    finally:
        if tmp_dir is not None:
            shutil.rmtree(tmp_dir, ignore_errors=True)
    if args.json is not None:
        print(f"wrote {args.json}")
    if staged:
        print(f"wrote {len(staged)} plots to {args.plots}")
    return 0
