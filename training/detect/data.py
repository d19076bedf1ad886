"""Full frames and their boxes for the 2D detector.

``DetectionDataset`` reads a split through ``datagen.reader.DatasetReader``: per frame the linear
Stokes image from ``pol/`` or, with ``source="raw"``, from the ``raw/`` mosaic through
``polarimetry.sensor.stokes_from_raw`` with the dataset's sensor camera (as ``training.data.PoseDataset``
does), the network input of ``training.detect.model.detector_input``, and as targets the
``bbox_visib`` of every instance with ``visib_fract >= min_visib_fract`` (and a visible pixel).
Frames without annotations (captures) give empty targets.

Boxes: a BOP box (x, y, w, h) spans the first to the last covered pixel centre; the detector works
with (x1, y1, x2, y2) = (x, y, x + w, y + h) and writes the inverse, so boxes round-trip exactly. A
target narrower than 1 px (a one-pixel-wide sliver: w = 0) is widened symmetrically to 1 px.

Training augmentation (each draw from ``np.random.default_rng([seed, epoch, index])``): a horizontal
flip (S2 negated: a mirror about the vertical axis maps AoLP phi to pi - phi) and
``training.augment.augment_stokes`` (per-colour gain, tone curve, blur, intensity noise: the same
physically consistent changes the teacher trains with). With ``p_background`` > 0, that share of the
draws also replaces every pixel outside the labelled objects' visible masks by a procedural surface
(``training.background.paste_background``), so that the detector does not learn the training set's
table and room as the only "not an object". With ``p_sensor`` > 0 and a ``sensor_camera``, that share
of the draws is finally seen through the target camera (``training.sensor_aug.sensor_roundtrip``:
mosaic, noise, quantisation and the inversion ``--source raw`` applies to a capture).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from datagen.reader import DatasetReader

from ..augment import AugmentConfig, augment_stokes
from ..background import BackgroundConfig, paste_background
from ..sensor_aug import sensor_roundtrip, sensor_share
from .model import detector_input

__all__ = ["DetectionDataset", "xywh_to_xyxy", "xyxy_to_xywh", "collate_frames", "SOURCES"]

SOURCES = ("pol", "raw")


def xywh_to_xyxy(b) -> np.ndarray:
    """BOP (x, y, w, h) -> (x1, y1, x2, y2). Shape: (..., 4) -> (..., 4) float64."""
    b = np.asarray(b, np.float64)
    return np.concatenate([b[..., :2], b[..., :2] + b[..., 2:]], -1)


def xyxy_to_xywh(b) -> np.ndarray:
    """(x1, y1, x2, y2) -> BOP (x, y, w, h). Shape: (..., 4) -> (..., 4) float64."""
    b = np.asarray(b, np.float64)
    return np.concatenate([b[..., :2], b[..., 2:] - b[..., :2]], -1)


def _gt_of(reader: DatasetReader, split: str, scene_id: int, im_id: int) -> list[dict]:
    try:
        return reader.gt(split, scene_id, im_id)
    except FileNotFoundError:  # a capture without annotations
        return []


class DetectionDataset(Dataset):
    """One item per frame of ``split``: dict(image (C, H, W) float32 tensor, boxes (N, 4) xyxy float32,
    labels (N,) int64 = obj_index + 1, scene_id, im_id).

    Args:
        root: dataset folder.
        split: split name (a missing split is a FileNotFoundError naming the folder).
        obj_ids: the classes, sorted (None: every object of models_info).
        inputs: ``training.detect.model.INPUTS`` key.
        train: augment (flip + ``augment``) when True.
        source: "pol" or "raw".
        min_visib_fract: instances below it are not targets.
        seed: base of the augmentation draws.
        p_background: share of training draws with a procedural background behind the objects.
        p_sensor: share of training draws seen through ``sensor_camera`` (needs one when > 0).
        sensor_camera: the target camera (``polarimetry.sensor.CameraModel``), e.g. the captures'.
    """

    def __init__(
        self,
        root: str | Path,
        split: str,
        obj_ids: list[int] | None = None,
        inputs: str = "rgb",
        train: bool = False,
        source: str = "pol",
        min_visib_fract: float = 0.1,
        seed: int = 0,
        augment: AugmentConfig | None = None,
        hflip: bool = True,
        p_background: float = 0.0,
        background: BackgroundConfig | None = None,
        p_sensor: float = 0.0,
        sensor_camera=None,
    ):
        if source not in SOURCES:
            raise ValueError(f"source: '{source}' unknown, expected one of {SOURCES}")
        self.reader = DatasetReader(root)
        self.root, self.split = Path(root), split
        if not (self.root / split).is_dir():
            raise FileNotFoundError(f"{self.root / split}: split '{split}' not found")
        infos = self.reader.models_info()
        self.obj_ids = sorted(infos) if obj_ids is None else sorted(int(o) for o in obj_ids)
        unknown = sorted(set(self.obj_ids) - set(infos))
        if unknown:
            raise ValueError(f"{self.root}: objects {unknown} not in models_info (obj_ids {sorted(infos)})")
        self.label_of = {oid: k + 1 for k, oid in enumerate(self.obj_ids)}
        self.inputs, self.train, self.source = inputs, bool(train), source
        self.min_visib_fract, self.seed, self.epoch = float(min_visib_fract), int(seed), 0
        self.augment = (augment or AugmentConfig()) if train else None
        self.hflip = bool(hflip) and self.train
        if not 0.0 <= p_background <= 1.0:
            raise ValueError(f"p_background: expected a probability in [0, 1], got {p_background}")
        self.p_background = float(p_background) if self.train else 0.0
        self.background = background or BackgroundConfig()
        self.camera_model = None
        if source == "raw":
            self.camera_model = self.reader.sensor_camera()
            if self.camera_model is None:
                raise ValueError(f"{self.root}: --source raw needs a sensor camera in dataset.json")
        self.frames = self.reader.frames(split)
        self.p_sensor = sensor_share(p_sensor, sensor_camera, source, self.train, self.reader, split)
        self.sensor_camera = sensor_camera

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.frames)

    def stokes(self, scene_id: int, im_id: int) -> np.ndarray:
        """Linear Stokes of the frame from the selected source. Shape: (3, H, W, C) float32."""
        from ..data import frame_stokes

        return frame_stokes(self.reader, self.split, scene_id, im_id, self.camera_model)

    def targets(self, scene_id: int, im_id: int) -> tuple[np.ndarray, np.ndarray]:
        """Boxes (N, 4) xyxy float64 and labels (N,) int64 of the instances that count (module docstring)."""
        boxes, labels = [], []
        for g in _gt_of(self.reader, self.split, scene_id, im_id):
            if g["obj_id"] not in self.label_of or g["px_count_visib"] <= 0:
                continue
            if g["visib_fract"] < self.min_visib_fract:
                continue
            boxes.append(xywh_to_xyxy(g["bbox_visib"]))
            labels.append(self.label_of[g["obj_id"]])
        b = np.asarray(boxes, np.float64).reshape(-1, 4)
        for lo, hi in ((0, 2), (1, 3)):  # widen degenerate boxes to 1 px about their centre
            c, half = 0.5 * (b[:, lo] + b[:, hi]), np.maximum(0.5 * (b[:, hi] - b[:, lo]), 0.5)
            b[:, lo], b[:, hi] = c - half, c + half
        return b, np.asarray(labels, np.int64)

    def object_pixels(self, scene_id: int, im_id: int) -> np.ndarray | None:
        """Union of the visible masks of every annotated instance (targets or not); None without
        annotations. Shape: (H, W) bool."""
        gts = _gt_of(self.reader, self.split, scene_id, im_id)
        if not gts:
            return None
        masks = [self.reader.mask_visib(self.split, scene_id, im_id, k) > 0 for k in range(len(gts))]
        return np.logical_or.reduce(masks)

    def __getitem__(self, i: int) -> dict:
        sid, iid = self.frames[i]
        S = self.stokes(sid, iid)  # (3, H, W, C)
        boxes, labels = self.targets(sid, iid)
        W = S.shape[2]
        if self.train:
            rng = np.random.default_rng([self.seed, self.epoch, i])
            flip = self.hflip and rng.random() < 0.5
            if self.p_background > 0 and rng.random() < self.p_background:
                keep = self.object_pixels(sid, iid)
                if keep is not None:
                    S = paste_background(S, keep, rng, self.background)
            if flip:
                S = S[:, :, ::-1].copy()
                S[2] = -S[2]
                boxes = np.stack([W - 1 - boxes[:, 2], boxes[:, 1], W - 1 - boxes[:, 0], boxes[:, 3]], 1)
            S = augment_stokes(S, rng, self.augment)
            if self.p_sensor > 0 and rng.random() < self.p_sensor:
                S = sensor_roundtrip(S, self.sensor_camera, rng)
        x = detector_input(torch.from_numpy(np.ascontiguousarray(np.moveaxis(S, 3, 1))), self.inputs)
        return {
            "image": x,
            "boxes": torch.as_tensor(boxes, dtype=torch.float32).reshape(-1, 4),
            "labels": torch.as_tensor(labels, dtype=torch.int64),
            "scene_id": int(sid),
            "im_id": int(iid),
        }


def collate_frames(items: list[dict]) -> list[dict]:
    """A batch is the list of items (torchvision detection models take lists of images)."""
    return list(items)
