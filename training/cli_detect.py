"""``polar6d detect``: train a 2D detector on a dataset (``train``), write the BOP detections JSON of a
split (``predict``), print AP50 per object of a split (``eval``), or write a labelled split's GT
visible boxes in the same format (``gt``). See docs/detect.md."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    from .detect.train import PRESETS

    # parser_class: the console script's parser, whose usage errors are one line
    sub = p.add_subparsers(dest="detect_command", metavar="ACTION", required=True, parser_class=type(p))
    t = sub.add_parser("train", help="train a detector on the dataset's train split (val: best.pt)")
    t.add_argument("--data", required=True, type=Path, help="dataset folder")
    t.add_argument(
        "--out", required=True, type=Path, help="run folder (config.json, metrics.jsonl, tb/, checkpoints/)"
    )
    t.add_argument(
        "--preset", choices=sorted(PRESETS), default=None, help="default cpu; on --resume: the run's"
    )
    t.add_argument("--steps", type=int, default=None, help="optimiser steps (the preset's by default)")
    t.add_argument("--batch-size", type=int, default=None, help="frames per step")
    t.add_argument("--lr", type=float, default=None, help="peak AdamW learning rate")
    t.add_argument("--seed", type=int, default=None, help="seed of the init, data order and augmentation")
    t.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    t.add_argument("--workers", type=int, default=None, help="DataLoader worker processes")
    t.add_argument(
        "--inputs",
        choices=["rgb", "rgb+pol"],
        default=None,
        help="network input channels (the preset's: rgb+pol for cpu and cpu-scratch, rgb for tiny)",
    )
    t.add_argument(
        "--pretrained",
        default=None,
        metavar="auto|none|PATH",
        help="backbone init: auto = the installed ImageNet EfficientNet-Lite0 (polar6d[pretrained]), "
        "none = random, or a Lite0 state_dict file",
    )
    t.add_argument("--source", choices=["pol", "raw"], default=None, help="inputs from pol/ or raw/ mosaics")
    t.add_argument(
        "--background",
        type=float,
        default=None,
        metavar="P",
        help="share of training frames with a procedural background behind the objects (the preset's)",
    )
    t.add_argument(
        "--sensor",
        type=float,
        default=None,
        metavar="P",
        help="share of training frames seen through the --sensor-camera's mosaic and noise (default 0)",
    )
    t.add_argument(
        "--sensor-camera",
        type=Path,
        default=None,
        metavar="DIR|YAML",
        help="the target camera's sensor model: a dataset whose dataset.json holds it (e.g. the captures) "
        "or the scene config that renders them (its sensor section)",
    )
    t.add_argument("--resume", action="store_true", help="continue the run in --out from checkpoints/last.pt")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    g = sub.add_parser(
        "gt",
        help="write a labelled split's GT visible boxes as a BOP detections JSON (score 1), to separate "
        "the detector from what runs on its boxes",
    )
    g.add_argument("--data", required=True, type=Path, help="dataset folder (with scene_gt*.json)")
    g.add_argument("--split", default="test", help="split (default: test)")
    g.add_argument("--out", required=True, type=Path, help="detections JSON (BOP format)")
    for name, what in (
        ("predict", "write the BOP detections JSON of a split"),
        ("eval", "print AP50 per object"),
    ):
        q = sub.add_parser(name, help=what)
        q.add_argument(
            "--checkpoint",
            required=name == "predict",
            type=Path,
            help="detector checkpoint (RUN/checkpoints/best.pt)",
        )
        q.add_argument("--data", required=True, type=Path, help="dataset folder")
        q.add_argument("--split", default="test", help="split (default: test)")
        q.add_argument(
            "--source", choices=["pol", "raw"], default="pol", help="inputs from pol/ or raw/ mosaics"
        )
        q.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="where to run the network")
        q.add_argument("--batch-size", type=int, default=4, help="frames per forward pass")
        q.add_argument("--no-progress", action="store_true", help="no progress bar")
        if name == "predict":
            q.add_argument("--out", required=True, type=Path, help="detections JSON (BOP format)")
        else:
            q.add_argument("--detections", type=Path, default=None, help="score this detections JSON instead")
            q.add_argument("--json", type=Path, default=None, help="also write the AP50 values here")


def _overrides(args) -> dict:
    ov = {}
    for flag in ("steps", "batch_size", "lr", "seed", "threads", "workers", "source", "background", "sensor"):
        v = getattr(args, flag)
        if v is not None:
            ov[flag] = v
    if args.sensor_camera is not None:
        ov["sensor_camera"] = sensor_camera_dict(args.sensor_camera)
    if args.pretrained is not None:
        ov["pretrained"] = None if args.pretrained == "none" else args.pretrained
    if args.inputs is not None:
        ov["model"] = {"inputs": args.inputs}
    return ov


def sensor_camera_dict(root: Path) -> dict:
    """The sensor camera of ``root`` as a CameraModel dict: a dataset folder (its dataset.json) or a
    scene config (its ``sensor`` section, so a camera can be simulated before its captures are
    rendered); UserError naming the file."""
    from datagen.reader import DatasetReader, config_sensor_camera
    from polar6d.cli import UserError
    from polar6d.errors import Polar6dError

    if root.is_file():
        try:
            d = config_sensor_camera(root)
        except Polar6dError as e:  # a bad scene config (ConfigError naming the key)
            raise UserError(str(e), f"--sensor-camera {root}") from e
        if d is None:
            raise UserError("has no sensor section (a scene config that writes raw/ mosaics has one)",
                            str(root))  # fmt: skip
        return d
    if not root.is_dir():
        raise UserError("not a dataset folder or scene config", f"--sensor-camera {root}")
    camera = DatasetReader(root).sensor_camera()
    if camera is None:
        raise UserError("has no sensor_camera (a dataset rendered or ingested with raw/ mosaics has one)",
                        str(root / "dataset.json"))  # fmt: skip
    return camera.to_dict()


def _train(args) -> int:
    from polar6d.cli import UserError

    from .detect.train import DetectTrainer, resolve

    if args.out.exists() and not args.out.is_dir():
        raise UserError("exists and is not a folder", str(args.out))
    names = {p.name for p in args.out.iterdir()} if args.out.is_dir() else set()
    if names and not names & {"config.json", "metrics.jsonl", "checkpoints", "tb"}:
        raise UserError("folder is not empty and holds no polar6d run; choose another --out", str(args.out))
    if args.resume:
        if args.preset is not None or _overrides(args):
            raise UserError("--resume continues the run as configured; give only --data and --out")
        cfg = None
    else:
        cfg = resolve(args.preset or "cpu", _overrides(args))
    trainer = DetectTrainer(cfg, args.data, args.out, resume=args.resume, progress=not args.no_progress)
    s = trainer.fit()
    print(f"detect train: {s['step']} steps, epoch {s['epoch']}, best {s['best']}; run in {args.out}")
    return 0


def _gt(args) -> int:
    from datagen.reader import DatasetReader
    from polar6d.cli import UserError

    from .detect.predict import gt_detections, write_detections

    if not (args.data / args.split).is_dir():
        raise UserError(f"split '{args.split}' not found", str(args.data / args.split))
    try:
        dets = gt_detections(DatasetReader(args.data), args.split)
    except (FileNotFoundError, KeyError) as e:
        raise UserError(f"split '{args.split}' has no ground truth ({e})", str(args.data)) from None
    n = write_detections(args.out, dets)
    print(f"detect gt: {n} GT visible boxes in {len(dets)} frames -> {args.out}")
    return 0


def _format_ap(ap: dict[int, float]) -> str:
    vals = [v for v in ap.values() if not math.isnan(v)]
    per = ", ".join(f"obj {k}: {'n/a' if math.isnan(v) else f'{v:.3f}'}" for k, v in ap.items())
    return f"AP50 mean {sum(vals) / len(vals) if vals else float('nan'):.3f} ({per})"


def _predict_or_eval(args) -> int:
    from polar6d.cli import UserError

    from .detect.predict import detect_split, write_detections

    if args.batch_size < 1:
        raise UserError(f"must be >= 1, got {args.batch_size}", "--batch-size")
    if not (args.data / args.split).is_dir():
        raise UserError(f"split '{args.split}' not found", str(args.data / args.split))
    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise UserError("no GPU is available", "--device cuda")
    if args.detect_command == "eval" and (args.checkpoint is None) == (args.detections is None):
        raise UserError("give either --checkpoint or --detections", "polar6d detect eval")
    if args.detect_command == "eval" and args.detections is not None:
        from datagen.layout import read_models_info

        from .data import read_detections

        dets, obj_ids = read_detections(args.detections), sorted(read_models_info(args.data))
    else:
        dets, secs, obj_ids = detect_split(
            args.checkpoint,
            args.data,
            args.split,
            args.source,
            args.device,
            args.batch_size,
            not args.no_progress,
        )
        if args.detect_command == "predict":
            n = write_detections(args.out, dets, secs)
            print(f"detect predict: {n} detections in {len(dets)} frames -> {args.out}")
            return 0
    from datagen.reader import DatasetReader

    from .detect.ap import ap_per_object, gt_for_ap

    try:
        gt = gt_for_ap(DatasetReader(args.data), args.split)
    except (FileNotFoundError, KeyError) as e:
        raise UserError(f"split '{args.split}' has no ground truth to score ({e})", str(args.data)) from None
    ap = ap_per_object(dets, gt, obj_ids)
    print(f"detect eval ({args.split}): {_format_ap(ap)}")
    if args.json is not None:
        args.json.write_text(
            json.dumps({str(k): (None if math.isnan(v) else v) for k, v in ap.items()}, indent=1)
        )
    return 0


def run(args) -> int:
    from polar6d.cli import UserError
    from polar6d.errors import Polar6dError

    try:
        if args.detect_command == "train":
            return _train(args)
        if args.detect_command == "gt":
            return _gt(args)
        return _predict_or_eval(args)
    except Polar6dError:
        raise  # printed by polar6d.cli as it is
    except (ValueError, FileNotFoundError) as e:  # the data pipeline's plain checks name the file or key
        raise UserError(str(e)) from e
