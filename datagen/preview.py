"""``polar6d preview DIR``: one contact sheet per frame to eyeball a dataset.

Tiles: S0 (tone-mapped), DoLP, AoLP hue (brightness = DoLP), S1/S0 and S2/S0 (diverging), visible
instance masks, GT normals, NOCS (when the dataset has ground truth), and the three physical
normal priors n_d, n_s1, n_s2 of
``polarimetry.normal_priors`` with each pixel's eta taken from its visible object's ``prior_eta``
(objects.json; background 1.5). Polarisation is taken from the RGB-summed Stokes vector (a sum of
incoherent light is a valid Stokes vector), which is what the priors see at their best SNR.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from . import layout

BACKGROUND_ETA = 1.5
PREVIEW_DIR = "preview"
COLUMNS = 4
MIN_TILE_WIDTH = 192  # px


def eta_map(reader, split: str, scene_id: int, im_id: int, height: int, width: int) -> np.ndarray:
    """Per-pixel refractive index: the visible instance's prior_eta, BACKGROUND_ETA elsewhere.

    Shape:
        -> (H, W) float64
    """
    objects = reader.objects()
    eta = np.full((height, width), BACKGROUND_ETA, dtype=np.float64)
    for g in reader.gt(split, scene_id, im_id):
        m = reader.mask_visib(split, scene_id, im_id, g["gt_id"])
        eta[m] = float(objects[g["obj_id"]]["prior_eta"])
    return eta


def frame_sheet(reader, split: str, scene_id: int, im_id: int) -> np.ndarray:
    """The contact sheet of one frame. Shape: -> (h, w, 3) uint8."""
    from polarimetry import aolp, dolp, normal_priors, vis

    cam = reader.camera(split, scene_id, im_id)
    H, W = cam["height"], cam["width"]
    S = reader.stokes(split, scene_id, im_id).astype(np.float64)
    S_sum = S[:3].sum(axis=-1)  # (3, H, W)
    rho = dolp(S_sum, 0)
    phi = aolp(S_sum, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        s0 = np.where(S_sum[0] > 0, S_sum[0], np.nan)
        s1, s2 = S_sum[1] / s0, S_sum[2] / s0
    has_gt = (layout.scene_dir(reader.root, split, scene_id) / "scene_gt.json").is_file()  # captures: no GT
    if has_gt:
        labels = np.zeros((H, W), dtype=np.int64)
        for g in reader.gt(split, scene_id, im_id):
            labels[reader.mask_visib(split, scene_id, im_id, g["gt_id"])] = g["gt_id"] + 1
        eta = eta_map(reader, split, scene_id, im_id, H, W)
    else:
        eta = np.full((H, W), BACKGROUND_ETA)
    n_d, n_s1, n_s2, valid = normal_priors(S_sum, eta, cam["K"], return_valid=True)
    priors = [np.where(valid[..., None], n, 0.0) for n in (n_d, n_s1, n_s2)]
    tiles = [
        ("S0", vis.tonemap_srgb8(S[0])),
        ("DoLP (0-0.5)", vis.dolp_to_rgb(rho, vmax=0.5)),
        ("AoLP (DoLP-weighted)", vis.aolp_to_rgb(phi, rho, dolp_max=0.5)),
        ("S1/S0", vis.signed_to_rgb(s1, vmax=1.0)),
        ("S2/S0", vis.signed_to_rgb(s2, vmax=1.0)),
    ]
    if has_gt:
        nocs = reader.nocs(split, scene_id, im_id)
        tiles += [
            ("visible masks", vis.mask_to_rgb(labels)),
            ("GT normals", vis.normals_to_rgb(reader.normals(split, scene_id, im_id))),
            ("NOCS", np.floor(np.clip(nocs, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)),
        ]
    tiles += [
        ("prior n_d" + ("" if has_gt else " (eta 1.5)"), vis.normals_to_rgb(priors[0])),
        ("prior n_s1", vis.normals_to_rgb(priors[1])),
        ("prior n_s2", vis.normals_to_rgb(priors[2])),
    ]
    k = max(1, math.ceil(MIN_TILE_WIDTH / W))  # small frames: nearest-neighbour zoom so labels fit
    return vis.contact_sheet([(name, img.repeat(k, 0).repeat(k, 1)) for name, img in tiles], columns=COLUMNS)


def write_previews(
    root: str | Path,
    split: str | None = None,
    out: str | Path | None = None,
    max_frames: int | None = None,
    progress: bool = True,
) -> list[Path]:
    """Write one PNG per frame, ``{out}/{split}_{scene:06d}_{im:06d}.png``; return their paths.

    Args:
        root: dataset folder.
        split: one split (default: every split of the dataset).
        out: output folder (default ``root/preview``).
        max_frames: at most this many frames (the first ones of each split, in order).
    """
    from tqdm import tqdm

    from polarimetry.io import write_png

    from .reader import DatasetReader

    reader = DatasetReader(root)
    splits = [split] if split is not None else [s for s in reader.splits() if s != PREVIEW_DIR]
    frames = []
    for sp in splits:
        frames += [(sp, s, i) for s, i in reader.frames(sp)]
    if max_frames is not None:
        frames = frames[:max_frames]
    out = Path(out) if out is not None else Path(root) / PREVIEW_DIR
    if not frames:
        return []  # nothing to write: not even the folder
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a folder (--out)")
    # all or nothing: sheets go to a hidden folder inside ``out`` and move into place only when every
    # frame succeeded, so a corrupt frame leaves neither new PNGs nor a new empty folder behind
    created = [d for d in (out, *out.parents) if not d.exists()]
    out.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=".preview.", dir=out))
    done = False
    try:
        staged = []
        for sp, s, i in tqdm(frames, desc="preview", unit="frame", disable=not progress):
            p = stage / f"{sp}_{s:06d}_{i:06d}.png"
            write_png(p, frame_sheet(reader, sp, s, i))
            staged.append(p)
        paths = []
        for p in staged:
            os.replace(p, out / p.name)
            paths.append(out / p.name)
        done = True
    finally:
        shutil.rmtree(stage, ignore_errors=True)
        if not done:
            for d in created:  # innermost first; only folders this call made, and only if empty
                with contextlib.suppress(OSError):
                    d.rmdir()
    return paths


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", help="dataset folder (written by polar6d generate or ingest)")
    parser.add_argument("--split", help="only this split (default: all)")
    parser.add_argument("--out", help="output folder (default: DATASET/preview)")
    parser.add_argument("--max", type=int, dest="max_frames", help="at most N frames")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from polar6d.cli import UserError
    from polar6d.errors import Polar6dError

    if args.max_frames is not None and args.max_frames < 1:
        raise UserError(f"expected an integer >= 1, got {args.max_frames}", "--max")
    try:
        paths = write_previews(args.dataset, args.split, args.out, args.max_frames, not args.no_progress)
    except Polar6dError:
        raise  # printed by polar6d.cli as it is (an unreadable EXR / PNG, an inconsistent dataset file)
    except (OSError, ValueError) as e:  # missing files, a file in the way of --out
        raise UserError(str(e)) from e
    except KeyError as e:  # str(KeyError) is the repr of its argument: quoted
        raise UserError(str(e.args[0]) if e.args else repr(e)) from e
    if not paths:
        raise UserError(f"{args.dataset}: no frames to preview")
    print(f"{len(paths)} preview(s) in {paths[0].parent}")
    return 0
