"""Pose training / inference samples: one square ROI per object instance (or detection), the Batch dict.

``PoseDataset`` reads a dataset through ``datagen.reader.DatasetReader`` and returns, per sample,
the cropped **linear Stokes** image (inputs are derived later, per batch and on the device, by
``training.modalities.assemble_inputs``), the targets at output resolution and the crop / object
information listed below. ``collate`` stacks samples into the Batch dict of tensors; ``build_loader``
gives a DataLoader whose order is a pure function of (seed, epoch) -- also under DDP -- so training
resumes exactly.

Per sample (R = input_res, O = output_res), numpy:
    stokes (3, C, R, R) float32 linear Stokes (C = 3, or 1 for a mono raw camera), prior_eta (),
    K, K_crop (3, 3) (K_crop at input res), box_xywh (4,) (the input box: GT bbox_visib or the
    detection, BOP x, y, w, h), image_wh (2,) (the frame's width, height), roi_center_px (2,),
    roi_size_px (),
    coords2d (2, O, O), mask_visib (1, O, O), nocs (3, O, O), normals (3, O, O) (both 0 outside
    this instance's visible mask), R_cam_obj (3, 3), t_cam_obj_m (3,), rot6d_allo (6,),
    site (3,) (``training.pose.site_encode``: dimensionless), model_points_m (P, 3), extent_m (3,),
    diameter_m (), sym_R (S_max, 3, 3) (identity first, padded with identities), sym_count (), obj_id,
    obj_index, scene_id, im_id, gt_id (-1 without a matched GT), has_gt (bool), score () (detector
    score, 1 for GT boxes).
Targets are resampled nearest (never blended); AoLP / DoLP are never resampled.

Symmetric objects (models_info lists symmetries): the pose target is T_cam_obj S* with S* the
symmetry that brings the allocentric rotation closest to the identity (``canonical_symmetry``), and
the NOCS target is re-expressed in that frame, so two views that look the same get the same targets
(Pitteri et al. 2019). R_cam_obj, t_cam_obj_m, rot6d_allo, site and nocs all follow T S*; normals
(camera frame) and the visible mask do not change.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from datagen.layout import read_json
from datagen.reader import DatasetReader
from eval.symmetry import axis_angle_matrix, symmetry_transforms

from .augment import AugmentConfig, augment_stokes
from .crops import crop_coords2d, crop_intrinsics, roi_dzi, roi_fixed, warp_linear, warp_nearest
from .pose import ego_to_allo, matrix_to_rot6d, site_encode
from .sensor_aug import sensor_roundtrip, sensor_share

__all__ = ["PoseDataset", "SampleRef", "collate", "build_loader", "DeterministicSampler"]
__all__ += ["model_points_subset", "symmetry_rotations", "read_detections", "canonical_symmetry"]
__all__ += ["nocs_apply_symmetry", "frame_stokes"]

SOURCES = ("pol", "raw")


@dataclass(frozen=True)
class SampleRef:
    """One sample: an instance (or detection) of a frame and its box (BOP x, y, w, h)."""

    scene_id: int
    im_id: int
    gt_id: int  # -1: a detection without a matching GT instance
    obj_id: int
    bbox: tuple[float, float, float, float]
    score: float = 1.0


def model_points_subset(points_mm: np.ndarray, n: int, obj_id: int) -> np.ndarray:
    """``n`` model vertices (metres), drawn deterministically per object (with replacement if fewer).

    Shape: (V, 3) mm -> (n, 3) float32 metres.
    """
    rng = np.random.default_rng([0x9E37, int(obj_id)])
    idx = rng.choice(len(points_mm), size=n, replace=len(points_mm) < n)
    return (np.asarray(points_mm, np.float64)[np.sort(idx)] * 1e-3).astype(np.float32)


def symmetry_rotations(model_info: dict, n_continuous: int = 36) -> np.ndarray:
    """Symmetry rotations of a model, identity first; continuous axes in ``n_continuous`` steps.

    Uses ``eval.symmetry.symmetry_transforms`` (bop_toolkit's expansion); translations are dropped
    (the point-matching loss compares rotations only). Shape: -> (S, 3, 3) float32.
    """
    step = math.pi / (n_continuous - 0.5)  # ceil(pi / step) == n_continuous steps over 360 degrees
    R, _ = symmetry_transforms(model_info, max_sym_disc_step=step)
    return R.astype(np.float32)


def canonical_symmetry(R_allo: np.ndarray, model_info: dict) -> tuple[np.ndarray, np.ndarray]:
    """The symmetry S* = (R_s, t_s) of the model that minimises the geodesic angle between R_allo R_s
    and the identity, over the model's symmetry set (``eval.symmetry``: S = C(theta) D, D one of the
    discrete transforms with the identity, C(theta) a rotation about a continuous axis, or none).

    The geodesic angle of R_allo R_s is arccos((tr(R_allo R_s) - 1) / 2), so S* maximises the trace.
    For a continuous axis a (unit) and M = R_D R_allo, with Rodrigues'
    C(theta) = cos(theta) I + sin(theta) [a]x + (1 - cos(theta)) a a^T,
        tr(M C(theta)) = A cos(theta) + B sin(theta) + a^T M a,
        A = tr(M) - a^T M a,  B = a . (M_23 - M_32, M_31 - M_13, M_12 - M_21)   (1-based),
    whose maximum over theta is at theta* = atan2(B, A), with value sqrt(A^2 + B^2) + a^T M a (any
    theta when A = B = 0). Discrete sets: the argmax over the listed transforms; both: the best
    (D, theta*) pair. The identity for objects without symmetries.

    Returns:
        R_s (3, 3), t_s (3,) mm, float64; p -> R_s p + t_s maps the model onto itself.
    """
    R_allo = np.asarray(R_allo, np.float64)
    disc = {k: v for k, v in model_info.items() if k == "symmetries_discrete"}
    disc_R, disc_t = symmetry_transforms(disc)  # identity first; validates the entries
    best = (-np.inf, np.eye(3), np.zeros(3))
    axes = model_info.get("symmetries_continuous") or []
    for R_d, t_d in zip(disc_R, disc_t, strict=True):
        if not axes:
            tr = float(np.trace(R_allo @ R_d))
            if tr > best[0] + 1e-12:
                best = (tr, R_d, t_d)
            continue
        M = R_d @ R_allo
        for sym in axes:
            a = np.asarray(sym["axis"], np.float64).reshape(3)
            a = a / np.linalg.norm(a)
            offset = np.asarray(sym["offset"], np.float64).reshape(3)
            aMa = float(a @ M @ a)
            A = float(np.trace(M)) - aMa
            B = float(a @ np.array([M[1, 2] - M[2, 1], M[2, 0] - M[0, 2], M[0, 1] - M[1, 0]]))
            tr = float(np.hypot(A, B)) + aMa
            if tr > best[0] + 1e-12:
                R_c = axis_angle_matrix(a, float(np.arctan2(B, A)) if A or B else 0.0)
                # composition as in eval.symmetry: C after D, C about the axis through `offset`
                best = (tr, R_c @ R_d, R_c @ t_d + offset - R_c @ offset)
    return best[1], best[2]


def nocs_apply_symmetry(
    nocs: np.ndarray, mask: np.ndarray, R_s: np.ndarray, t_s_mm: np.ndarray, lo_mm: np.ndarray, size_mm
) -> np.ndarray:
    """NOCS of the same surface points in the frame of the pose T S: p' = R_s^T (p - t_s), renormalised.

    p_mm = lo + nocs * size (the models_info box), nocs' = clip((p' - lo) / size, 0, 1) (clipping only
    trims the sub-mm sag of faceted bodies of revolution past their box), 0 outside ``mask``.

    Shape: nocs (..., 3) in [0, 1], mask (...) bool -> (..., 3) float32.
    """
    lo, size = np.asarray(lo_mm, np.float64), np.asarray(size_mm, np.float64)
    p_mm = lo + np.asarray(nocs, np.float64) * size
    q = (p_mm - np.asarray(t_s_mm, np.float64)) @ np.asarray(R_s, np.float64)  # rows: (R_s^T (p - t))^T
    out = np.clip((q - lo) / size, 0.0, 1.0) * np.asarray(mask)[..., None]
    return out.astype(np.float32)


def read_detections(path: str | Path, score_min: float = 0.0) -> dict[tuple[int, int], list[dict]]:
    """BOP detections JSON (list of {scene_id, image_id, category_id, bbox [x, y, w, h], score}).

    Returns: {(scene_id, im_id): [dict(obj_id, bbox, score)]} with score >= score_min.
    """
    p = Path(path)
    dets = read_json(p)  # names the file when it is missing or not JSON
    if not isinstance(dets, list):
        raise ValueError(f"{p}: expected a list of BOP detections")
    out: dict[tuple[int, int], list[dict]] = {}
    for k, d in enumerate(dets):
        try:
            key = (int(d["scene_id"]), int(d["image_id"]))
            bbox = tuple(float(x) for x in d["bbox"])
            score = float(d.get("score", 1.0))
            obj_id = int(d["category_id"])
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{p}: detection [{k}] needs scene_id, image_id, category_id, bbox") from e
        if len(bbox) != 4 or not all(map(math.isfinite, bbox)) or bbox[2] <= 0 or bbox[3] <= 0:
            raise ValueError(f"{p}: detection [{k}].bbox must be 4 finite values with w, h > 0")
        if score >= score_min:
            out.setdefault(key, []).append({"obj_id": obj_id, "bbox": bbox, "score": score})
    return out


def frame_stokes(
    reader: DatasetReader, split: str, scene_id: int, im_id: int, camera_model=None
) -> np.ndarray:
    """Linear Stokes of a whole frame: ``pol/`` (``camera_model`` None) or the ``raw/`` mosaic through
    ``stokes_from_raw`` with that sensor camera (``--source raw``). Shape: (3, H, W, C) float32."""
    if camera_model is not None:
        from polarimetry.sensor import stokes_from_raw

        raw = reader.raw(split, scene_id, im_id)
        if raw is None:
            raise FileNotFoundError(f"{reader.root}: frame {scene_id}/{im_id} has no raw/ mosaic")
        return stokes_from_raw(raw, camera_model)
    return reader.stokes(split, scene_id, im_id)[:3]


def _iou_xywh(a, b) -> float:
    ax1, ay1, bx1, by1 = a[0] + a[2], a[1] + a[3], b[0] + b[2], b[1] + b[3]
    iw = max(0.0, min(ax1, bx1) - max(a[0], b[0]))
    ih = max(0.0, min(ay1, by1) - max(a[1], b[1]))
    inter = iw * ih
    union = a[2] * a[3] + b[2] * b[3] - inter
    return inter / union if union > 0 else 0.0


class PoseDataset(Dataset):
    """Samples of the Batch dict (module docstring), one per visible instance or per detection.

    Args:
        root: dataset folder (read through ``DatasetReader``).
        split: split name.
        modality: a key of ``training.modalities.MODALITIES`` (kept for the consumer; the sample
            always carries the Stokes crop, inputs are made per batch).
        input_res, output_res: R and O.
        train: DZI + augmentation (else a fixed pad-1.5 ROI, no augmentation).
        min_visib_fract: instances below this visible fraction (or with no visible pixel) are skipped.
        source: "pol" (clean Stokes) or "raw" (the sensor mosaic through ``stokes_from_raw`` with the
            dataset's sensor camera).
        boxes: "gt" (the visible GT box) or the path of a BOP detections JSON (one sample per
            detection; GT matched by obj_id and IoU >= ``match_iou`` when the split has GT).
        seed: the base of every random draw (DZI, augmentation): sample i of epoch e draws from
            ``np.random.default_rng([seed, e, i])``, independent of workers.
        augment: augmentation strengths; None / True: ``AugmentConfig()`` when training (none at
            test), False: none.
        n_model_points, n_sym_steps: model point count and continuous-symmetry discretisation.
        obj_ids: train / predict these objects only (None: all objects of models_info); obj_index
            numbers them in sorted order. Detections of other objects are skipped.
        consistent_symmetries: targets of symmetric objects through ``canonical_symmetry`` (module
            docstring); False: as rendered (only L_R's minimum over the symmetries copes with them).
        labels: False: never open a label file (scene_gt*.json, masks, depth, normals, NOCS), as for
            unlabelled captures; every sample is then a detection without GT (``has_gt`` False).
        min_score: detections scoring below this are skipped.
        best_per_object: keep only the highest-scoring detection of each object in a frame (for
            scenes that hold each object at most once, as the BOP / PPP-Net datasets do).
        p_sensor: share of training draws whose whole frame is seen through ``sensor_camera`` first
            (``training.sensor_aug.sensor_roundtrip``: the target camera's mosaic, blur, contrast and
            noise, inverted as ``--source raw`` reads a capture); 0 at test. Needs source "pol".
        sensor_camera: the target camera (``polarimetry.sensor.CameraModel``), e.g. the captures'.
    """

    def __init__(
        self,
        root: str | Path,
        split: str,
        modality: str = "polrgb+phyn",
        input_res: int = 256,
        output_res: int = 64,
        train: bool = True,
        min_visib_fract: float = 0.1,
        source: str = "pol",
        boxes: str | Path = "gt",
        seed: int = 0,
        augment: AugmentConfig | bool | None = None,
        n_model_points: int = 3000,
        n_sym_steps: int = 36,
        dzi: dict | None = None,
        pad: float = 1.5,
        match_iou: float = 0.5,
        reader: DatasetReader | None = None,
        obj_ids: list[int] | tuple[int, ...] | None = None,
        consistent_symmetries: bool = True,
        labels: bool = True,
        min_score: float = 0.0,
        best_per_object: bool = False,
        p_sensor: float = 0.0,
        sensor_camera=None,
    ):
        from .modalities import MODALITIES

        if modality not in MODALITIES:
            raise ValueError(f"modality: '{modality}' unknown, expected one of {sorted(MODALITIES)}")
        if source not in SOURCES:
            raise ValueError(f"source: '{source}' unknown, expected one of {SOURCES}")
        if input_res <= 0 or output_res <= 0:
            raise ValueError(f"input_res / output_res must be > 0, got {input_res} / {output_res}")
        self.reader = reader if reader is not None else DatasetReader(root)
        self.split, self.modality, self.train = split, modality, bool(train)
        self.input_res, self.output_res = int(input_res), int(output_res)
        self.source, self.seed, self.epoch = source, int(seed), 0
        if augment is None or augment is True:
            augment = AugmentConfig() if train else None
        self.augment = augment or None  # False: no augmentation
        self.dzi = {"scale_range": 0.25, "shift_range": 0.25, "pad": pad, **(dzi or {})}
        self.pad = float(pad)
        self.camera_model = None
        if source == "raw":
            self.camera_model = self.reader.sensor_camera()
            if self.camera_model is None:
                raise ValueError(f"{self.reader.root}: source='raw' needs a sensor camera in dataset.json")
        self.p_sensor = sensor_share(p_sensor, sensor_camera, source, self.train, self.reader, split)
        self.sensor_camera = sensor_camera

        objects, infos = self.reader.objects(), self.reader.models_info()
        self.model_obj_ids = sorted(infos)
        if obj_ids is None:
            self.obj_ids = list(self.model_obj_ids)
        else:
            self.obj_ids = sorted({int(o) for o in obj_ids})
            unknown = sorted(set(self.obj_ids) - set(infos))
            if unknown or not self.obj_ids:
                raise ValueError(
                    f"{self.reader.root}: objects {unknown or '(none)'} not in models_info "
                    f"(obj_ids {self.model_obj_ids})"
                )
        self.consistent_symmetries = bool(consistent_symmetries)
        self.labels = bool(labels)
        self.min_score, self.best_per_object = float(min_score), bool(best_per_object)
        self.models_info = {oid: infos[oid] for oid in self.obj_ids}
        self.diameter_m = {oid: np.float32(infos[oid]["diameter"] * 1e-3) for oid in self.obj_ids}
        self.obj_index = {oid: k for k, oid in enumerate(self.obj_ids)}
        self.prior_eta = {oid: float(objects[oid]["prior_eta"]) for oid in self.obj_ids}
        self.model_points = {
            oid: model_points_subset(self.reader.model_points_mm(oid), n_model_points, oid)
            for oid in self.obj_ids
        }
        self.extent_m = {
            oid: np.array([infos[oid][f"size_{a}"] for a in "xyz"], np.float32) * 1e-3 for oid in self.obj_ids
        }
        syms = {oid: symmetry_rotations(infos[oid], n_sym_steps) for oid in self.obj_ids}
        self.sym_max = max(len(s) for s in syms.values())
        self.sym_R, self.sym_count = {}, {}
        for oid, s in syms.items():
            pad_R = np.broadcast_to(np.eye(3, dtype=np.float32), (self.sym_max - len(s), 3, 3))
            self.sym_R[oid] = np.concatenate([s, pad_R])
            self.sym_count[oid] = len(s)

        self.samples = self._index(boxes, float(min_visib_fract), float(match_iou))

    # -------------------------------------------------------------------------------- index
    def _gt(self, scene_id: int, im_id: int) -> list[dict]:
        if not self.labels:
            return []
        try:
            return self.reader.gt(self.split, scene_id, im_id)
        except FileNotFoundError:  # real captures without annotations
            return []

    def _index(self, boxes, min_visib_fract: float, match_iou: float) -> list[SampleRef]:
        frames = self.reader.frames(self.split)
        refs: list[SampleRef] = []
        if isinstance(boxes, str) and boxes == "gt":
            for sid, iid in frames:
                for g in self._gt(sid, iid):
                    if g["obj_id"] not in self.obj_index:
                        continue
                    if g["px_count_visib"] > 0 and g["visib_fract"] >= min_visib_fract:
                        refs.append(
                            SampleRef(sid, iid, g["gt_id"], g["obj_id"], tuple(map(float, g["bbox_visib"])))
                        )
            return refs
        dets = read_detections(boxes, self.min_score)
        for sid, iid in frames:
            gts = self._gt(sid, iid)
            frame_dets = dets.get((sid, iid), [])
            if self.best_per_object:
                best: dict[int, dict] = {}
                for d in frame_dets:
                    if d["obj_id"] not in best or d["score"] > best[d["obj_id"]]["score"]:
                        best[d["obj_id"]] = d
                frame_dets = list(best.values())
            for d in frame_dets:
                if d["obj_id"] not in self.model_obj_ids:
                    raise ValueError(
                        f"{boxes}: detection of obj_id {d['obj_id']} not in the dataset's models"
                    )
                if d["obj_id"] not in self.obj_index:
                    continue  # an object this model does not estimate
                best, best_iou = -1, match_iou
                for g in gts:
                    if g["obj_id"] == d["obj_id"] and g["px_count_visib"] > 0:
                        iou = _iou_xywh(d["bbox"], g["bbox_visib"])
                        if iou >= best_iou:
                            best, best_iou = g["gt_id"], iou
                refs.append(SampleRef(sid, iid, best, d["obj_id"], d["bbox"], d["score"]))
        return refs

    def set_epoch(self, epoch: int) -> None:
        """Select the random draws of an epoch (called by ``build_loader``)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.samples)

    # -------------------------------------------------------------------------------- sample
    def full_stokes(self, scene_id: int, im_id: int) -> np.ndarray:
        """Linear Stokes of the whole frame from the selected source. Shape: (3, H, W, C) float32."""
        return frame_stokes(self.reader, self.split, scene_id, im_id, self.camera_model)

    def __getitem__(self, i: int) -> dict:
        ref = self.samples[i]
        R_in, O = self.input_res, self.output_res
        cam = self.reader.camera(self.split, ref.scene_id, ref.im_id)
        K, H, W = cam["K"], cam["height"], cam["width"]
        rng = np.random.default_rng([self.seed, self.epoch, i])
        if self.train:
            center, size = roi_dzi(ref.bbox, rng, (H, W), **self.dzi)
        else:
            center, size = roi_fixed(ref.bbox, self.pad, (H, W))

        S = self.full_stokes(ref.scene_id, ref.im_id)  # (3, H, W, C)
        if self.p_sensor > 0 and rng.random() < self.p_sensor:  # the mosaic tiles whole frames, not crops
            S = sensor_roundtrip(S, self.sensor_camera, rng)
        C = S.shape[-1]
        crop = warp_linear(np.moveaxis(S, 0, 2).reshape(H, W, 3 * C), center, size, R_in)
        S_crop = np.moveaxis(crop.reshape(R_in, R_in, 3, C), 2, 0)  # (3, R, R, C)
        if self.augment is not None:
            S_crop = augment_stokes(S_crop, rng, self.augment)
        stokes = np.ascontiguousarray(np.moveaxis(S_crop, 3, 1), dtype=np.float32)  # (3, C, R, R)

        oid = ref.obj_id
        sample = {
            "stokes": stokes,
            "prior_eta": np.float32(self.prior_eta[oid]),
            "K": K.astype(np.float32),
            "K_crop": crop_intrinsics(K, center, size, R_in).astype(np.float32),
            "box_xywh": np.asarray(ref.bbox, np.float32),
            "image_wh": np.array([W, H], np.int64),
            "roi_center_px": np.asarray(center, np.float32),
            "roi_size_px": np.float32(size),
            "coords2d": crop_coords2d(center, size, O, W, H),
            "obj_id": np.int64(oid),
            "obj_index": np.int64(self.obj_index[oid]),
            "scene_id": np.int64(ref.scene_id),
            "im_id": np.int64(ref.im_id),
            "gt_id": np.int64(ref.gt_id),
            "score": np.float32(ref.score),
            "model_points_m": self.model_points[oid],
            "extent_m": self.extent_m[oid],
            "diameter_m": self.diameter_m[oid],
            "sym_R": self.sym_R[oid],
            "sym_count": np.int64(self.sym_count[oid]),
        }
        sample.update(self._targets(ref, K, H, W, center, size))
        return sample

    def _targets(self, ref: SampleRef, K, H: int, W: int, center, size: float) -> dict:
        O = self.output_res
        if ref.gt_id < 0:
            z = np.zeros
            return {
                "has_gt": np.bool_(False),
                "mask_visib": z((1, O, O), np.float32),
                "nocs": z((3, O, O), np.float32),
                "normals": z((3, O, O), np.float32),
                "R_cam_obj": np.eye(3, dtype=np.float32),
                "t_cam_obj_m": z(3, np.float32),
                "rot6d_allo": matrix_to_rot6d(torch.eye(3)).numpy(),
                "site": z(3, np.float32),
            }
        sp, sid, iid = self.split, ref.scene_id, ref.im_id
        pose = self._pose_targets(ref, K, center, size)
        m = warp_nearest(self.reader.mask_visib(sp, sid, iid, ref.gt_id), center, size, O)
        nocs = warp_nearest(self.reader.nocs(sp, sid, iid), center, size, O) * m[..., None]
        normals = warp_nearest(self.reader.normals(sp, sid, iid), center, size, O) * m[..., None]
        R_s, t_s_mm = pose.pop("R_s"), pose.pop("t_s_mm")
        if R_s is not None:
            info = self.models_info[ref.obj_id]
            lo = [info[f"min_{a}"] for a in "xyz"]
            size_mm = [info[f"size_{a}"] for a in "xyz"]
            nocs = nocs_apply_symmetry(nocs, m, R_s, t_s_mm, lo, size_mm)
        return {
            "has_gt": np.bool_(True),
            "mask_visib": m[None].astype(np.float32),
            "nocs": np.ascontiguousarray(np.moveaxis(nocs, 2, 0), np.float32),
            "normals": np.ascontiguousarray(np.moveaxis(normals, 2, 0), np.float32),
            **pose,
        }

    def _pose_targets(self, ref: SampleRef, K, center, size: float) -> dict:
        """Pose targets of a GT instance (no image read): R_cam_obj, t_cam_obj_m, rot6d_allo, site, and
        the symmetry applied, R_s (None when none) and t_s_mm."""
        g = self._gt(ref.scene_id, ref.im_id)[ref.gt_id]
        T = g["T_cam_obj_mm"]
        R = torch.as_tensor(T[:3, :3], dtype=torch.float64)
        t_m = torch.as_tensor(T[:3, 3] * 1e-3, dtype=torch.float64)
        R_s = t_s_mm = None
        if self.consistent_symmetries and self.sym_count[ref.obj_id] > 1:
            R_s, t_s_mm = canonical_symmetry(ego_to_allo(R, t_m).numpy(), self.models_info[ref.obj_id])
            t_m = t_m + R @ torch.as_tensor(t_s_mm * 1e-3)  # T S: x = R (R_s p + t_s) + t
            R = R @ torch.as_tensor(R_s)
        site = site_encode(
            t_m,
            torch.as_tensor(np.asarray(K, np.float64)),
            torch.as_tensor(np.asarray(center, np.float64)),
            torch.tensor(float(size), dtype=torch.float64),
            torch.tensor(float(self.diameter_m[ref.obj_id]), dtype=torch.float64),
        )
        return {
            "R_cam_obj": R.numpy().astype(np.float32),
            "t_cam_obj_m": t_m.numpy().astype(np.float32),
            "rot6d_allo": matrix_to_rot6d(ego_to_allo(R, t_m)).numpy().astype(np.float32),
            "site": site.numpy().astype(np.float32),
            "R_s": R_s,
            "t_s_mm": t_s_mm,
        }

    def site_statistics(self) -> np.ndarray:
        """Mean SITE target per class over the split's GT samples, with the test-time ROI (no DZI: its
        scale and shift are zero-mean, and site is linear in them up to clipping), from the GT alone.

        Shape: -> (len(obj_ids), 3) float32; a class without samples gets (0, 0, ln(pad)).
        """
        sums = np.zeros((len(self.obj_ids), 3))
        counts = np.zeros(len(self.obj_ids))
        for ref in self.samples:
            if ref.gt_id < 0:
                continue
            cam = self.reader.camera(self.split, ref.scene_id, ref.im_id)
            center, size = roi_fixed(ref.bbox, self.pad, (cam["height"], cam["width"]))
            k = self.obj_index[ref.obj_id]
            sums[k] += self._pose_targets(ref, cam["K"], center, size)["site"]
            counts[k] += 1
        mean = np.tile([0.0, 0.0, math.log(self.pad)], (len(self.obj_ids), 1))
        seen = counts > 0
        mean[seen] = sums[seen] / counts[seen, None]
        return mean.astype(np.float32)


# ---------------------------------------------------------------------------------------- loading


def collate(samples: list[dict]) -> dict:
    """Stack per-sample dicts into the Batch dict of tensors (numbers -> (B,) tensors)."""
    if not samples:
        raise ValueError("collate: empty batch")
    out = {}
    for k in samples[0]:
        vals = [s[k] for s in samples]
        out[k] = torch.from_numpy(np.stack([np.asarray(v) for v in vals]))
    return out


class DeterministicSampler(Sampler[int]):
    """Sample order as a pure function of (seed, epoch), split over ranks like ``DistributedSampler``.

    Shuffled: ``np.random.default_rng([seed, epoch]).permutation(n)``; the list is padded by
    wrapping (or truncated with ``drop_last``) to a multiple of ``num_replicas`` and rank r takes
    every num_replicas-th index from r. ``start`` skips this rank's first indices (exact resume).
    """

    def __init__(
        self,
        n: int,
        shuffle: bool,
        seed: int,
        epoch: int,
        num_replicas: int = 1,
        rank: int = 0,
        drop_last: bool = False,
        start: int = 0,
    ):
        if not 0 <= rank < num_replicas:
            raise ValueError(f"rank {rank} not in [0, {num_replicas})")
        order = np.random.default_rng([int(seed), int(epoch)]).permutation(n) if shuffle else np.arange(n)
        if drop_last:
            order = order[: (n // num_replicas) * num_replicas]
        elif n % num_replicas and n > 0:
            extra = num_replicas - n % num_replicas
            order = np.concatenate([order, np.resize(order, extra)])
        self.indices = [int(i) for i in order[rank::num_replicas][int(start) :]]

    def __iter__(self):
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


def _worker_init(_: int) -> None:
    import cv2

    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def build_loader(
    dataset: Dataset,
    batch_size: int,
    shuffle: bool,
    seed: int,
    epoch: int,
    distributed: bool = False,
    *,
    num_workers: int = 0,
    drop_last: bool | None = None,
    start_batch: int = 0,
    pin_memory: bool = False,
) -> DataLoader:
    """A DataLoader with a (seed, epoch)-deterministic order (``DeterministicSampler``).

    Args:
        distributed: split over the ranks of the initialised ``torch.distributed`` process group.
        drop_last: drop the last incomplete batch (default: ``shuffle``, i.e. when training).
        start_batch: skip this many batches of this rank (resume mid-epoch).
    """
    if batch_size <= 0:
        raise ValueError(f"batch_size must be > 0, got {batch_size}")
    drop_last = shuffle if drop_last is None else drop_last
    world, rank = 1, 0
    if distributed:
        import torch.distributed as dist

        if not dist.is_initialized():
            raise RuntimeError("build_loader(distributed=True) needs an initialised torch.distributed group")
        world, rank = dist.get_world_size(), dist.get_rank()
    if hasattr(dataset, "set_epoch"):
        dataset.set_epoch(epoch)
    sampler = DeterministicSampler(
        len(dataset), shuffle, seed, epoch, world, rank, drop_last=drop_last, start=start_batch * batch_size
    )
    return DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        collate_fn=collate,
        num_workers=num_workers,
        drop_last=drop_last,
        pin_memory=pin_memory,
        worker_init_fn=_worker_init if num_workers > 0 else None,
        multiprocessing_context=_worker_context() if num_workers > 0 else None,
    )


def _worker_context():
    """Loader workers fork from a clean forkserver, never from this process: a plain fork copies
    whatever thread pools are running here (Dr.Jit/LLVM, OpenCV) and can deadlock the children
    (seen in the full test suite). The server preloads torch and this module, so forks stay cheap."""
    import multiprocessing as mp

    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["torch", __name__])
    return ctx
