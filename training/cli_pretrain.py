"""``polar6d pretrain``: supervised teacher (PPP-Net) training on a synthetic dataset.

Multi-GPU / multi-process: launch the same command under torchrun, e.g.
``torchrun --nproc_per_node=2 --standalone -m polar6d pretrain --data D --out RUN ...``.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from .config import DEVICES, MODALITIES, PRESETS, SECTIONS, ConfigError, field_help


def _obj_ids(text: str) -> list[int]:
    """``--objects 1,3`` -> [1, 3]; anything else is a usage error naming the flag."""
    try:
        ids = [int(x) for x in text.split(",")]
    except ValueError:
        ids = []
    if not ids:
        raise argparse.ArgumentTypeError(f"expected comma-separated obj_ids such as 1,3, got {text!r}")
    return ids


# flag -> (config key, type); help texts come from the config schema's field descriptions
_FLAGS = {
    "--objects": ("train.objects", _obj_ids),
    "--modality": ("model.modality", str),
    "--max-steps": ("train.max_steps", int),
    "--epochs": ("train.epochs", int),
    "--batch-size": ("train.batch_size", int),
    "--workers": ("train.workers", int),
    "--device": ("train.device", str),
    "--seed": ("train.seed", int),
    "--lr": ("optim.lr", float),
    "--threads": ("train.threads", int),
    "--source": ("train.source", str),
    "--init": ("train.init", str),
    "--sensor": ("train.sensor", float),
}


def _help(key: str) -> str:
    section, name = key.split(".")
    return field_help(SECTIONS[section]).get(name, "")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, type=Path, help="dataset folder (BOP + polarimetric layout)")
    p.add_argument(
        "--out", required=True, type=Path, help="run folder (config.json, metrics.jsonl, tb/, checkpoints/)"
    )
    p.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default=None,
        help="config preset (default cpu-small; on --resume: the run's)",
    )
    for flag, (key, typ) in _FLAGS.items():
        kw = {"choices": list(DEVICES)} if flag == "--device" else {}
        if flag == "--modality":
            kw = {"choices": list(MODALITIES)}
        if flag == "--objects":
            kw = {"metavar": "ID[,ID]"}
        if flag == "--source":
            kw = {"choices": ["pol", "raw"]}
        if flag == "--init":
            kw = {"metavar": "CKPT"}
        p.add_argument(flag, type=typ, default=None, help=_help(key), **kw)
    p.add_argument(
        "--sensor-camera",
        type=Path,
        default=None,
        metavar="DIR|YAML",
        help="the target camera of --sensor: a dataset whose dataset.json holds it (e.g. the captures) or "
        "the scene config that renders them (its sensor section)",
    )
    p.add_argument(
        "--no-normals", action="store_true", help="switch the normals off: " + _help("model.use_normals")
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=JSON",
        help="any other config field, e.g. --set model.stages=3 --set loss.w_rot=2 (keys: config.json)",
    )
    p.add_argument("--resume", action="store_true", help="continue the run in --out from checkpoints/last.pt")
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = "config keys for --set (section.key: help):\n" + "\n".join(
        f"  {sec}.{name}: {text}" for sec, cls in SECTIONS.items() for name, text in field_help(cls).items()
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _overrides(args) -> dict:
    ov = {}
    for flag, (key, _) in _FLAGS.items():
        v = getattr(args, flag[2:].replace("-", "_"))
        if v is not None:
            ov[key] = v
    if args.epochs is not None and args.max_steps is None:
        ov["train.max_steps"] = None  # --epochs alone sets the run length, over a preset's max_steps
    if args.no_normals:
        ov["model.use_normals"] = False
    if args.sensor_camera is not None:
        from .cli_detect import sensor_camera_dict

        ov["train.sensor_camera"] = sensor_camera_dict(args.sensor_camera)
    ov.update(parse_set(args.set))
    return ov


def parse_set(items: list[str], form: str = "SECTION.KEY=VALUE") -> dict:
    """``--set KEY=VALUE`` items -> {KEY: VALUE}, the value read as JSON (else kept as the string);
    an item without ``=`` is a ConfigError naming it and the expected ``form``."""
    out = {}
    for item in items:
        key, sep, val = item.partition("=")
        if not sep:
            raise ConfigError(f"expected {form}", f"--set {item}")
        try:
            out[key.strip()] = json.loads(val)
        except json.JSONDecodeError:
            out[key.strip()] = val
    return out


def build_config(args):
    """The run's config: the preset (or, on --resume, the checkpoint's config) + command-line overrides."""
    from .checkpoint import load_checkpoint
    from .config import from_dict, resolve, to_dict

    ov = _overrides(args)
    if args.resume:
        ckpt = load_checkpoint(args.out / "checkpoints" / "last.pt")
        base = to_dict(from_dict(ckpt["config"]))
        if args.preset is not None:
            base["preset"] = args.preset  # a different preset is reported as a mismatch by the trainer
        return from_dict(base, ov)
    return resolve(args.preset or "cpu-small", ov)


# what a run folder holds (Trainer): an --out with none of these and other files is someone else's folder
RUN_ENTRIES = frozenset({"config.json", "metrics.jsonl", "checkpoints", "tb", "plots"})


def check_out_folder(
    out: Path, resume: bool, error: type[Exception], extra_entries: frozenset | set = frozenset()
) -> None:
    """Refuse an --out that is a file, or a non-empty folder that is not a polar6d run (none of
    ``RUN_ENTRIES`` | ``extra_entries`` in it)."""
    if out.exists() and not out.is_dir():
        raise error(f"{out}: --out exists and is not a folder")
    if not resume and out.is_dir():
        names = {p.name for p in out.iterdir()}
        if names and not names & (RUN_ENTRIES | set(extra_entries)):
            raise error(f"{out}: folder is not empty and holds no polar6d run; choose another --out")


def remove_unfinished(created: list[Path], out: Path) -> None:
    """Delete the folders this command created, unless a checkpoint made it into them."""
    ckpts = out / "checkpoints"
    if not created or (ckpts.is_dir() and any(ckpts.iterdir())):
        return
    shutil.rmtree(created[-1], ignore_errors=True)  # the outermost new folder: all of it is ours


def run(args) -> int:
    from polar6d.cli import UserError
    from polar6d.errors import Polar6dError

    from .losses import NonFiniteLossError
    from .trainer import Trainer

    check_out_folder(args.out, args.resume, UserError)
    # folders this run creates: removed again if it fails before its first checkpoint (no partial run)
    created = [d for d in (args.out, *args.out.parents) if not d.exists()]
    try:
        cfg = build_config(args)
        trainer = Trainer(cfg, args.data, args.out, resume=args.resume, progress=not args.no_progress)
        summary = trainer.fit()
    except (ValueError, FileNotFoundError, NonFiniteLossError) as e:
        remove_unfinished(created, args.out)
        if isinstance(e, Polar6dError):
            raise  # polar6d.cli prints it as it is
        # the trainer's own checks (batch size vs ranks or samples, a missing split) and a diverged
        # loss: plain exceptions whose message names the key, the file or the step
        raise UserError(str(e)) from e
    finally:
        import torch.distributed as dist

        if dist.is_available() and dist.is_initialized():
            dist.destroy_process_group()
    if trainer.dist.main:
        refit = summary.get("refit")
        took = ""
        if refit is not None:
            took = f", head refit {refit['score']} ({'best.pt' if refit['best'] else 'refit.pt, not better'})"
        print(
            f"pretrain: {summary['step']} steps, epoch {summary['epoch']}, best {summary['best']}{took}; "
            f"run in {args.out}"
            + (f", its weight average in {summary['average']}" if summary["average"] else "")
        )
    return 0
