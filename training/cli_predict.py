"""``polar6d predict``: run a teacher or student checkpoint on a dataset split; write the BOP results
CSV and, for a teacher, beside it the ROI npz (``{csv_stem}_roi.npz``: predicted normals and mask per
estimate)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--checkpoint",
        required=True,
        type=Path,
        help="teacher or student checkpoint (RUN/checkpoints/best.pt; its kind is read from it)",
    )
    p.add_argument("--data", required=True, type=Path, help="dataset folder")
    p.add_argument("--split", default="test", help="split to predict (default: test)")
    p.add_argument("--out", required=True, type=Path, help="results CSV (BOP format; t in mm)")
    boxes = p.add_mutually_exclusive_group(required=True)
    boxes.add_argument("--gt-boxes", action="store_true", help="crop around the visible GT boxes")
    boxes.add_argument(
        "--detections",
        type=Path,
        help="BOP detections JSON ([{scene_id, image_id, category_id, bbox, score}])",
    )
    p.add_argument(
        "--min-score", type=float, default=0.0, help="with --detections: skip detections scoring below this"
    )
    p.add_argument(
        "--best-per-object",
        action="store_true",
        help="with --detections: only each object's highest-scoring detection per frame",
    )
    p.add_argument(
        "--source",
        default="pol",
        choices=["pol", "raw"],
        help="inputs: pol (Stokes) | raw (the raw/ mosaics through the dataset's sensor camera)",
    )
    p.add_argument(
        "--translation",
        default="site",
        choices=["site", "box"],
        help="site: the network's translation | box: fitted to the input box at the predicted rotation "
        "(all four edges, else three with the fourth occluded, else the network's; README, Teacher protocol)",
    )
    p.add_argument(
        "--rotation",
        default="net",
        choices=["net", "template", "aolp"],
        help="net: the network's rotation | template: a teacher's predicted normals and mask matched to "
        "rendered views of the model, where the match scores at least --template-min-score | aolp: the "
        "network's rotation and the 24 best distinct templates (ranked by the maps and the measured AoLP), "
        "the one whose rendered normals explain the measured AoLP best (README, Teacher protocol)",
    )
    p.add_argument(
        "--template-min-score",
        type=float,
        default=None,
        help="with --rotation template or aolp: keep the network's rotation below this match score "
        "(default 0.45)",
    )
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="where to run the network")
    p.add_argument("--batch-size", type=int, default=16, help="crops per forward pass")
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    from polar6d.cli import UserError
    from polar6d.errors import Polar6dError

    from .predict import predict

    if args.batch_size < 1:
        raise UserError(f"must be >= 1, got {args.batch_size}", "--batch-size")
    if args.workers < 0:
        raise UserError(f"must be >= 0, got {args.workers}", "--workers")
    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise UserError("no GPU is available", "--device cuda")
    if not (args.data / args.split).is_dir():
        raise UserError(f"split '{args.split}' not found", str(args.data / args.split))
    # these options are predict()'s keyword arguments of the same names
    keys = ("detections", "device", "batch_size", "workers", "source", "min_score", "best_per_object")
    opts = {k: getattr(args, k) for k in keys + ("translation", "rotation")}
    if args.template_min_score is not None:
        if args.rotation not in ("template", "aolp"):
            raise UserError("needs --rotation template or aolp", "--template-min-score")
        opts["template_min_score"] = args.template_min_score
    report: dict = {}
    try:
        n = predict(
            args.checkpoint,
            args.data,
            args.split,
            args.out,
            progress=not args.no_progress,
            report=report,
            **opts,
        )
    except Polar6dError:
        raise  # printed by polar6d.cli as it is
    except ValueError as e:  # the data pipeline's plain checks (a detections JSON, the obj_ids)
        raise UserError(str(e)) from e
    print(f"predict: {n} estimates -> {args.out}")
    if "translation" in report:
        kinds = ", ".join(f"{k} {v}" for k, v in report["translation"].items())
        print(f"predict: translation fitted to the box: {kinds}")
    if "rotation" in report:
        r = report["rotation"]
        print(f"predict: rotation from templates {r['template']}, from the network {r['net']}")
    return 0
