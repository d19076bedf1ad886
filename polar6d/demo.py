"""``polar6d demo [--out DIR]``: generate the demo dataset (``scenes/demo.yaml``) and its previews.

Resumable: rerunning keeps the frames already on disk (``polar6d generate`` resumes) and rewrites
the previews.
"""

from __future__ import annotations

import argparse
from pathlib import Path

DEFAULT_OUT = Path("out/demo")


def demo_config_path() -> Path:
    """scenes/demo.yaml of this checkout."""
    return Path(__file__).resolve().parents[1] / "scenes" / "demo.yaml"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default=str(DEFAULT_OUT), help=f"dataset folder (default: {DEFAULT_OUT})")
    parser.add_argument("--workers", type=int, help="worker processes (default: one per core)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from datagen.preview import write_previews
    from datagen.runner import generate

    from .errors import UserError

    cfg = demo_config_path()
    if not cfg.is_file():
        raise UserError("demo scene config not found (is this a full checkout?)", str(cfg))
    if args.workers is not None and args.workers < 0:
        raise UserError(f"expected an integer >= 0, got {args.workers}", "--workers")
    out = Path(args.out)
    res = generate(cfg, out, workers=args.workers, progress=not args.no_progress)
    previews = write_previews(out, progress=not args.no_progress)
    print(f"demo dataset: {out.resolve()} ({res.n_rendered} rendered, {res.n_resumed} resumed)")
    print(f"previews:     {(out / 'preview').resolve()} ({len(previews)} contact sheets)")
    return 0
