"""Detections of a split with a detector checkpoint, as the BOP detections JSON.

The file is a list of {scene_id, image_id, category_id (= obj_id), bbox [x, y, w, h], score, time}
(the BOP 2D-detection results format; ``time`` is the frame's inference seconds), what
``training.data.read_detections`` and ``polar6d predict --detections`` read. Written atomically after
every frame succeeded. Boxes follow the BOP convention of ``bbox_visib`` (``training.detect.data``).
"""

from __future__ import annotations

import time
from pathlib import Path

import torch

from datagen.layout import atomic_write_bytes, to_json_bytes

from .data import DetectionDataset
from .train import load_detector, predict_frames

__all__ = ["detect_split", "write_detections", "detections_to_bop", "gt_detections"]


def detections_to_bop(dets: dict[tuple[int, int], list[dict]], seconds: dict | None = None) -> list[dict]:
    """{(scene_id, im_id): [dict(obj_id, bbox, score)]} -> the BOP list, frames in sorted order."""
    out = []
    for (sid, iid), ds in sorted(dets.items()):
        for d in ds:
            out.append(
                {
                    "scene_id": int(sid),
                    "image_id": int(iid),
                    "category_id": int(d["obj_id"]),
                    "bbox": [float(v) for v in d["bbox"]],
                    "score": float(d["score"]),
                    "time": float((seconds or {}).get((sid, iid), -1.0)),
                }
            )
    return out


def write_detections(path: str | Path, dets: dict, seconds: dict | None = None) -> int:
    """Write the BOP detections JSON; returns the number of detections."""
    rows = detections_to_bop(dets, seconds)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(Path(path), to_json_bytes(rows))
    return len(rows)


def gt_detections(reader, split: str) -> dict[tuple[int, int], list[dict]]:
    """The split's ground-truth visible boxes as detections (score 1): every instance ``gt_for_ap``
    lists (a visible pixel, its ``bbox_visib``, as ``PoseDataset``'s ``boxes="gt"``) whose box has a
    positive width and height. For protocols that separate the detector from what runs on its boxes
    (``polar6d detect gt``). Shape: {(scene_id, im_id): [dict(obj_id, bbox, score)]}, as ``detect_split``."""
    from .ap import gt_for_ap

    return {
        key: [
            {"obj_id": int(g["obj_id"]), "bbox": [float(v) for v in g["bbox"]], "score": 1.0}
            for g in gts
            if g["bbox"][2] > 0 and g["bbox"][3] > 0
        ]
        for key, gts in gt_for_ap(reader, split).items()
    }


def detect_split(
    checkpoint: str | Path,
    data_root: str | Path,
    split: str,
    source: str = "pol",
    device: str = "cpu",
    batch_size: int = 4,
    progress: bool = True,
) -> tuple[dict, dict, list[int]]:
    """Run a detector over a split: ({(scene_id, im_id): detections}, {key: seconds per frame}, obj_ids).

    The split needs no annotations. The checkpoint's objects must be among the dataset's models.
    """
    dev = torch.device(device)
    model, cfg, state = load_detector(checkpoint, dev)
    obj_ids = [int(o) for o in state["obj_ids"]]
    from .model import DetectorConfig

    ds = DetectionDataset(
        data_root, split, obj_ids=obj_ids, inputs=DetectorConfig.from_dict(cfg.model).inputs, source=source
    )
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(ds), desc="detect", unit="frame", dynamic_ncols=True)
    t0 = time.perf_counter()
    try:
        dets = predict_frames(model, ds, dev, batch_size, progress=bar)
    finally:
        if bar is not None:
            bar.close()
    per_frame = (time.perf_counter() - t0) / max(len(ds), 1)
    return dets, {k: per_frame for k in dets}, obj_ids
