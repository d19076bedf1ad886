"""``polar6d finetune``: S2P3 self-supervised fine-tuning of a student on unlabelled captures
(``training.finetune``; the loss terms in ``training.selfsup``)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from .config import FinetuneConfig, field_help


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--teacher", required=True, type=Path, help="teacher checkpoint (pretrain's best.pt)")
    p.add_argument(
        "--student",
        required=True,
        type=Path,
        help="student checkpoint to start from (pretrain --preset student-cpu's best.pt)",
    )
    p.add_argument("--data", required=True, type=Path, help="the captures (dataset layout; no labels read)")
    p.add_argument("--split", default="train", help="split of the captures to fine-tune on (default: train)")
    p.add_argument(
        "--detections", required=True, type=Path, help="BOP detections JSON of that split (the ROIs)"
    )
    p.add_argument("--out", required=True, type=Path, help="run folder (metrics.jsonl, tb/, checkpoints/)")
    p.add_argument("--steps", type=int, default=None, help=field_help(FinetuneConfig)["steps"])
    p.add_argument(
        "--source",
        default="pol",
        choices=["pol", "raw"],
        help="inputs: pol (Stokes) | raw (the raw/ mosaics through the dataset's sensor camera)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="finetune.KEY=JSON",
        help="any setting below, e.g. --set finetune.w_physics=0 --set finetune.lambda_weighting=false",
    )
    p.add_argument("--resume", action="store_true", help="continue the run in --out from checkpoints/last.pt")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = "settings for --set (finetune.key: help):\n" + "\n".join(
        f"  finetune.{name}: {text}" for name, text in field_help(FinetuneConfig).items()
    )


def _config(args, resume_cfg: dict | None) -> FinetuneConfig:
    from .cli_pretrain import parse_set
    from .config import ConfigError

    for item in args.set:  # only this command's section
        if "=" in item and not item.partition("=")[0].strip().startswith("finetune."):
            raise ConfigError("expected finetune.KEY=VALUE", f"--set {item}")
    merged = dict(resume_cfg or {})
    for key, val in parse_set(args.set, "finetune.KEY=VALUE").items():
        merged[key.partition(".")[2]] = val
    if args.steps is not None:
        merged["steps"] = args.steps
    return FinetuneConfig(**merged)


def passive_openmp_workers(environ=os.environ) -> None:
    """``OMP_WAIT_POLICY=PASSIVE`` unless the caller set a policy; only takes effect before torch is
    imported (libgomp reads it when it loads). Why: a fine-tuning step alternates torch's OpenMP pool
    with Dr.Jit's thread pool, and torch's idle workers spin by default. Alone on a 2-core machine that
    costs nothing, but with a second such process on the cores each ran 100 steps in 399 s instead of
    31 s; passive workers: 44 s each, and 31 s alone (measured, docs/selfsup.md)."""
    environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def run(args) -> int:
    passive_openmp_workers()
    from polar6d.cli import UserError

    from .checkpoint import load_checkpoint
    from .cli_pretrain import check_out_folder, remove_unfinished
    from .finetune import Finetuner

    check_out_folder(args.out, args.resume, UserError, extra_entries={"pseudo_labels.pt", "finetune.json"})
    resume_cfg = None
    if args.resume and (args.out / "checkpoints" / "last.pt").is_file():
        resume_cfg = load_checkpoint(args.out / "checkpoints" / "last.pt").get("finetune")
    cfg = _config(args, resume_cfg)
    inputs = {"--teacher": args.teacher, "--student": args.student, "--detections": args.detections}
    for what, path in inputs.items():
        if not path.is_file():
            raise UserError(f"{path}: {what} file not found")
    if not (args.data / args.split).is_dir():
        raise UserError(f"split '{args.split}' not found", str(args.data / args.split))
    created = [d for d in (args.out, *args.out.parents) if not d.exists()]
    try:
        ft = Finetuner(
            args.teacher,
            args.student,
            args.data,
            args.split,
            args.detections,
            args.out,
            cfg,
            source=args.source,
            resume=args.resume,
            progress=not args.no_progress,
        )
        summary = ft.fit()
    except BaseException:
        remove_unfinished(created, args.out)
        raise
    print(
        f"finetune: {summary['step']} steps (pseudo labels {summary['pseudo_label_s']:.0f} s); run in "
        f"{args.out}, student in {args.out / 'checkpoints' / 'best.pt'}"
        + (f", its weight average in {summary['average']}" if summary["average"] else "")
    )
    return 0
