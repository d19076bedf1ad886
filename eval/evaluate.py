"""Match pose estimates to ground-truth instances and aggregate per-object scores (any BOP dataset).

Needs only ``models/`` (PLY in mm + ``models_info.json``), the split's ``scene_gt.json`` files and the
estimates; normal metrics also read ``normal/`` and ``mask_visib/``.

Matching, per (scene, image, object) — as bop_toolkit's ``eval_calc_errors`` (``n_top = -1``) and
``pose_matching.match_poses``:
  * only the top-k estimates by score are considered, k = number of GT instances of that object in that
    image (so with one instance, the highest-scoring estimate counts; extra estimates are ignored);
    ties in score keep file order (a stable sort);
  * estimates are visited by decreasing score; each takes the not-yet-matched GT instance with the
    strictly smallest error below the threshold (ties: the lower gt_id); a GT instance left unmatched is
    a miss. This is done separately for ADD, ADD-S and ADD(-S) at threshold ``threshold * diameter``
    (the test is error / diameter < threshold, bop_toolkit's exact arithmetic);
  * as bop_toolkit, an estimate whose centre is a diameter or more from the GT centre has an infinite
    error for matching (``||t_e - t_g|| >= diameter``).
Per-instance errors for AUC, means and plots use the same greedy matching by ADD(-S) without a
threshold (every finite-error estimate among the top-k takes its nearest free instance; NaN errors never
match), so a GT instance has one error — infinite if nothing matched it. With one instance per object
per image (the usual case) both matchings give the same pair.

``ad_gt_t`` (rotation alone): each GT instance's estimate from that threshold-free pairing (the one
that gives re / te) is scored again with the GT instance's translation in place of its own; a hit iff
that ADD(-S) / diameter < threshold. With exact translations it equals ADD(-S) recall (one instance per
object per image); with exact rotations every instance with an estimate is a hit, however wrong the
translations are.

``min_visib`` (``scene_gt_info.json``'s ``visib_fract``): GT instances below it are excluded — neither
hits nor misses. They still take part in the matching above (top-k counts them, estimates may take
them), and an estimate matched to an excluded instance is dropped with it rather than counted as false
or handed to another instance. bop_toolkit instead limits top-k to its targets and never matches an
invalid GT; the rule here keeps an estimate of a hidden instance from displacing or stealing a visible
one's. With ``min_visib = 0`` (the default) nothing is excluded and scene_gt_info.json is not read.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from datagen.layout import (
    MODELS_INFO,
    OBJECTS,
    frame_path,
    instance_path,
    list_scenes,
    model_path,
    read_json,
    read_model_points_mm,
    read_models_info,
    read_scene_gt,
    read_scene_gt_info,
    scene_dir,
)
from polar6d.errors import Polar6dError

from . import metrics
from .results import PoseEstimate, RoiPredictions, resample_nearest
from .symmetry import is_symmetric, symmetry_transforms

ERROR_TYPES = ("add", "adds", "ad")
# ERROR_TYPES + ADD(-S) with the GT translation substituted (see the module docstring)
INSTANCE_ERRORS = (*ERROR_TYPES, "ad_gt_t")


class EvalError(Polar6dError):
    """Inconsistent or missing evaluation input; the message names the file / id."""


@dataclass
class GtInstance:
    scene_id: int
    im_id: int
    gt_id: int
    obj_id: int
    R: np.ndarray  # (3, 3) R_cam_obj
    t_mm: np.ndarray  # (3,)
    visib_fract: float = float("nan")  # from scene_gt_info.json; NaN when not read (min_visib = 0)


@dataclass
class InstanceResult:
    """Outcome for one GT instance. ``est_index`` indexes the estimates list (-1: none matched)."""

    gt: GtInstance
    est_index: int = -1
    errors_mm: dict = field(default_factory=lambda: dict.fromkeys(INSTANCE_ERRORS, float("inf")))
    re_deg: float = float("nan")
    te_mm: float = float("nan")
    hit: dict = field(default_factory=lambda: dict.fromkeys(INSTANCE_ERRORS, False))


@dataclass
class ObjectModel:
    obj_id: int
    points_mm: np.ndarray  # (V, 3)
    diameter_mm: float
    symmetric: bool
    sym_R: np.ndarray  # (S, 3, 3)
    sym_t: np.ndarray  # (S, 3)
    name: str


@dataclass
class EvalResult:
    instances: list[InstanceResult]  # the counted ones (visib_fract >= min_visib)
    objects: dict[int, ObjectModel]
    n_est: dict[int, int]  # estimates per object on images with GT
    n_est_ignored: int  # estimates on images of the split without GT (or not in the split)
    summary: dict  # the JSON document (see ``summarise``)
    excluded: list[InstanceResult] = field(default_factory=list)  # below min_visib, with their matches


# -------------------------------------------------------------------------------------- inputs


def load_gt(
    root: str | Path, split: str, with_visib: bool = False
) -> dict[tuple[int, int], list[GtInstance]]:
    """All GT instances of a split, keyed by (scene_id, im_id); gt_id = index in scene_gt.json.
    ``with_visib`` also reads each instance's ``visib_fract`` from scene_gt_info.json."""
    try:
        scenes = list_scenes(root, split)
    except FileNotFoundError as e:
        raise EvalError(str(e)) from None
    if not scenes:
        raise EvalError(f"{Path(root) / split}: no scene folders in split '{split}'")
    gt: dict[tuple[int, int], list[GtInstance]] = {}
    for scene_id in scenes:
        path = scene_dir(root, split, scene_id) / "scene_gt.json"
        try:
            scene_gt = read_scene_gt(root, split, scene_id)
        except (FileNotFoundError, ValueError, KeyError, TypeError) as e:
            msg = str(e) if str(path) in str(e) else f"{path}: {type(e).__name__}: {e}"
            raise EvalError(msg) from None
        visib = _load_visib(root, split, scene_id, scene_gt) if with_visib else {}
        for im_id, insts in scene_gt.items():
            gt[(scene_id, im_id)] = [
                GtInstance(
                    scene_id,
                    im_id,
                    k,
                    int(g["obj_id"]),
                    g["cam_R_m2c"],
                    g["cam_t_m2c"],
                    visib[im_id][k] if with_visib else float("nan"),
                )
                for k, g in enumerate(insts)
            ]
    return gt


def _load_visib(root, split, scene_id, scene_gt: dict) -> dict[int, list[float]]:
    """visib_fract per image and gt_id from scene_gt_info.json, checked against scene_gt.json."""
    path = scene_dir(root, split, scene_id) / "scene_gt_info.json"
    if not path.is_file():
        raise EvalError(f"{path}: not found (needed for --min-visib)")
    try:
        info = read_scene_gt_info(root, split, scene_id)
    except (ValueError, TypeError, AttributeError) as e:
        raise EvalError(str(e) if str(path) in str(e) else f"{path}: {type(e).__name__}: {e}") from None
    out = {}
    for im_id, insts in scene_gt.items():
        entries = info.get(im_id)
        if not isinstance(entries, list) or len(entries) != len(insts):
            n = len(entries) if isinstance(entries, list) else "no"
            raise EvalError(f"{path}: image {im_id} has {n} entries, scene_gt.json has {len(insts)}")
        try:
            out[im_id] = [float(e["visib_fract"]) for e in entries]
        except (KeyError, TypeError, ValueError):
            raise EvalError(f"{path}: image {im_id}: every entry needs a numeric 'visib_fract'") from None
    return out


def load_objects(
    root: str | Path, obj_ids, symmetric_ids: set[int] | None = None, max_sym_disc_step: float = 0.01
) -> dict[int, ObjectModel]:
    """Models, diameters and symmetries of ``obj_ids``. ``symmetric_ids`` overrides which objects are
    scored with ADD-S (default: those whose models_info lists a symmetry)."""
    info_path = Path(root) / MODELS_INFO
    try:
        info = read_models_info(root)
    except (FileNotFoundError, ValueError) as e:
        raise EvalError(str(e)) from None
    names = {}
    if (Path(root) / OBJECTS).is_file():  # optional: names for the tables
        try:
            names = {int(k): str(v.get("name", k)) for k, v in read_json(Path(root) / OBJECTS).items()}
        except (ValueError, AttributeError, TypeError) as e:
            raise EvalError(f"{Path(root) / OBJECTS}: expected {{obj_id: {{'name': ...}}}} ({e})") from None
    out = {}
    for obj_id in sorted(set(obj_ids)):
        if obj_id not in info:
            raise EvalError(f"{info_path}: no entry for obj_id {obj_id}")
        entry = info[obj_id]
        d = entry.get("diameter")
        if not isinstance(d, (int, float)) or not np.isfinite(d) or d <= 0:
            raise EvalError(f"{info_path}: obj_id {obj_id}: 'diameter' must be a positive number, got {d!r}")
        try:
            sym_R, sym_t = symmetry_transforms(entry, max_sym_disc_step)
        except ValueError as e:
            raise EvalError(f"{info_path}: obj_id {obj_id}: {e}") from None
        try:
            pts = read_model_points_mm(root, obj_id)
        except (FileNotFoundError, ValueError) as e:
            raise EvalError(str(e)) from None
        except Exception as e:  # trimesh raises many types for a corrupt file
            raise EvalError(
                f"{model_path(root, obj_id)}: unreadable model ({type(e).__name__}: {e})"
            ) from None
        symmetric = is_symmetric(entry) if symmetric_ids is None else obj_id in symmetric_ids
        out[obj_id] = ObjectModel(
            obj_id, pts, float(d), symmetric, sym_R, sym_t, names.get(obj_id, str(obj_id))
        )
    return out


# ------------------------------------------------------------------------------------ matching


def match_greedy(errors: np.ndarray, threshold: float) -> np.ndarray:
    """bop_toolkit's greedy matching: rows (estimates) in the given order (decreasing score) each take
    the free column (GT) with the strictly smallest error below ``threshold``; NaN never matches.

    Shape: errors (E, G) -> (E,) int, matched column or -1.
    """
    n_e, n_g = errors.shape
    taken = np.zeros(n_g, dtype=bool)
    out = np.full(n_e, -1, dtype=np.int64)
    for r in range(n_e):
        best, best_g = threshold, -1
        for g in range(n_g):
            if not taken[g] and errors[r, g] < best:
                best, best_g = errors[r, g], g
        if best_g >= 0:
            taken[best_g] = True
            out[r] = best_g
    return out


def evaluate_poses(
    root: str | Path,
    split: str,
    estimates: list[PoseEstimate],
    threshold: float = 0.1,
    auc_max_mm: float = 100.0,
    symmetric_ids: set[int] | None = None,
    source: str = "results",
    progress: bool = False,
    min_visib: float = 0.0,
) -> EvalResult:
    """Score ``estimates`` against the split's GT (see the module docstring for the matching).

    ``source`` names the estimates' file in error messages. ``min_visib`` > 0 counts only GT instances
    with ``visib_fract >= min_visib`` (the others go to ``EvalResult.excluded``).
    """
    gt = load_gt(root, split, with_visib=min_visib > 0)
    gt_obj_ids = {g.obj_id for insts in gt.values() for g in insts}
    info = _models_info_or_error(root)
    for e in estimates:
        if e.obj_id not in info:
            raise EvalError(f"{source}:{e.line}: obj_id {e.obj_id} is not in {Path(root) / MODELS_INFO}")
    objects = load_objects(root, gt_obj_ids, symmetric_ids)

    by_group: dict[tuple[int, int, int], list[int]] = defaultdict(list)
    n_est: dict[int, int] = defaultdict(int)
    n_ignored = 0
    for i, e in enumerate(estimates):
        if (e.scene_id, e.im_id) not in gt:
            n_ignored += 1
            continue
        by_group[(e.scene_id, e.im_id, e.obj_id)].append(i)
        n_est[e.obj_id] += 1

    all_instances: list[InstanceResult] = []
    groups = []
    for (scene_id, im_id), insts in sorted(gt.items()):
        for obj_id in sorted({g.obj_id for g in insts}):
            groups.append((scene_id, im_id, obj_id, [g for g in insts if g.obj_id == obj_id]))
    from tqdm import tqdm

    for scene_id, im_id, obj_id, gts in tqdm(groups, desc="evaluate", unit="obj-im", disable=not progress):
        res = [InstanceResult(gt=g) for g in gts]
        all_instances.extend(res)
        est_idx = by_group.get((scene_id, im_id, obj_id), [])
        # top-k by score, stable for ties (python's sort is stable; negate instead of reverse=True)
        est_idx = sorted(est_idx, key=lambda i: -estimates[i].score)[: len(gts)]
        if not est_idx:
            continue
        _score_group(objects[obj_id], [estimates[i] for i in est_idx], est_idx, res, threshold)

    # exclusion after matching: excluded instances keep the estimates they took (module docstring)
    def counted(r: InstanceResult) -> bool:
        return min_visib <= 0 or r.gt.visib_fract >= min_visib

    instances = [r for r in all_instances if counted(r)]
    excluded = [r for r in all_instances if not counted(r)]
    n_excluded: dict[int, int] = defaultdict(int)
    for r in excluded:
        n_excluded[r.gt.obj_id] += 1
    summary = summarise(instances, objects, n_est, threshold, auc_max_mm, n_excluded)
    summary["settings"] = {
        "data": str(root),
        "split": split,
        "results": source,
        "threshold": threshold,
        "auc_max_mm": auc_max_mm,
        "min_visib": min_visib,
        "n_gt_excluded": len(excluded),
        "n_est_dropped": sum(r.est_index >= 0 for r in excluded),
        "n_est_ignored": n_ignored,
    }
    return EvalResult(instances, objects, dict(n_est), n_ignored, summary, excluded)


def _models_info_or_error(root) -> dict:
    try:
        return read_models_info(root)
    except (FileNotFoundError, ValueError) as e:
        raise EvalError(str(e)) from None


def _score_group(obj: ObjectModel, ests: list[PoseEstimate], est_idx: list[int], res, threshold) -> None:
    """Errors of the top-k estimates (sorted by score) against the group's GT instances, then matching."""
    n_e, n_g = len(ests), len(res)
    err = {k: np.full((n_e, n_g), np.nan) for k in ERROR_TYPES}
    far = np.zeros((n_e, n_g), dtype=bool)
    for r, e in enumerate(ests):
        for c, inst in enumerate(res):
            g = inst.gt
            err["add"][r, c] = metrics.add(e.R, e.t_mm, g.R, g.t_mm, obj.points_mm)
            err["adds"][r, c] = metrics.adds(e.R, e.t_mm, g.R, g.t_mm, obj.points_mm)
            far[r, c] = not (np.linalg.norm(e.t_mm - g.t_mm) < obj.diameter_mm)
    err["ad"] = err["adds"] if obj.symmetric else err["add"]

    # recall matching, per error type, exactly as bop_toolkit (normalised error, strict <, far -> inf)
    for k in ERROR_TYPES:
        e_norm = np.where(far, np.inf, err[k] / obj.diameter_mm)
        for c in match_greedy(e_norm, threshold):
            if c >= 0:
                res[c].hit[k] = True

    # one error per instance (no threshold), by ADD(-S)
    for r, c in enumerate(match_greedy(err["ad"], np.inf)):
        if c < 0:
            continue
        inst, e = res[c], ests[r]
        inst.est_index = est_idx[r]
        inst.errors_mm = {k: float(err[k][r, c]) for k in ERROR_TYPES}
        # the rotation alone: this pair's ADD(-S) with the GT translation in place of the estimate's
        g = inst.gt
        e_gt_t = metrics.ad(e.R, g.t_mm, g.R, g.t_mm, obj.points_mm, obj.symmetric)
        inst.errors_mm["ad_gt_t"] = e_gt_t
        inst.hit["ad_gt_t"] = bool(e_gt_t / obj.diameter_mm < threshold)
        if obj.symmetric:
            inst.re_deg, inst.te_mm = metrics.re_te_sym(
                e.R, e.t_mm, inst.gt.R, inst.gt.t_mm, obj.sym_R, obj.sym_t
            )
        else:
            inst.re_deg, inst.te_mm = metrics.re(e.R, inst.gt.R), metrics.te(e.t_mm, inst.gt.t_mm)


# --------------------------------------------------------------------------------- aggregation


def _nanmean(x) -> float:
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else float("nan")


def _nanmedian(x) -> float:
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else float("nan")


def summarise(instances, objects, n_est, threshold, auc_max_mm, n_excluded=None) -> dict:
    """The JSON document: per object (keyed by str(obj_id)) recall percentages (unrounded: add, adds,
    ad and ad_gt_t = ADD(-S) with the GT translation), AUC of ADD(-S) over [0, auc_max_mm] in percent,
    mean / median rotation (deg, symmetry-aware) and translation (mm) errors over matched instances;
    ``n_gt`` counts the scored instances, ``n_gt_excluded`` those below min_visib (an object with none
    scored is left out); ``mean`` = unweighted mean over objects (sums for counts)."""
    n_excluded = n_excluded or {}
    per_obj: dict[str, dict] = {}
    for obj_id, obj in sorted(objects.items()):
        insts = [r for r in instances if r.gt.obj_id == obj_id]
        n_gt = len(insts)
        if n_gt == 0:
            continue
        row = {
            "name": obj.name,
            "symmetric": obj.symmetric,
            "diameter_mm": obj.diameter_mm,
            "n_gt": n_gt,
            "n_gt_excluded": int(n_excluded.get(obj_id, 0)),
            "n_est": int(n_est.get(obj_id, 0)),
            "n_matched": sum(r.est_index >= 0 for r in insts),
        }
        for k in INSTANCE_ERRORS:
            row[k] = 100.0 * sum(r.hit[k] for r in insts) / n_gt
        row["auc_ad"] = 100.0 * metrics.auc([r.errors_mm["ad"] for r in insts], auc_max_mm)
        row["re_deg_mean"] = _nanmean([r.re_deg for r in insts])
        row["te_mm_mean"] = _nanmean([r.te_mm for r in insts])
        row["re_deg_median"] = _nanmedian([r.re_deg for r in insts])
        row["te_mm_median"] = _nanmedian([r.te_mm for r in insts])
        per_obj[str(obj_id)] = row
    mean: dict = {}
    if per_obj:
        rows = list(per_obj.values())
        for k in ("n_gt", "n_gt_excluded", "n_est", "n_matched"):
            mean[k] = int(sum(r[k] for r in rows))
        for k in (*INSTANCE_ERRORS, "auc_ad", "re_deg_mean", "te_mm_mean", "re_deg_median", "te_mm_median"):
            mean[k] = _nanmean([r[k] for r in rows])
    return {"objects": per_obj, "mean": mean}


# ------------------------------------------------------------------------------ normal metrics


def evaluate_normals(
    root: str | Path, split: str, result: EvalResult, roi: RoiPredictions, progress: bool = False
) -> dict[int, dict]:
    """Normal-angle metrics and mask IoU of the ROI predictions of matched estimates, per object.

    For each GT instance with a matched estimate, the GT normals (``normal/{im}.exr``) and the GT visible
    mask (``mask_visib/{im}_{gt}.png``) are resampled into that estimate's ROI box (nearest, see
    ``results.resample_nearest``); the angles are taken inside the resampled GT mask and pooled over all
    the object's ROIs (every pixel counts once). Unmatched (extra) estimates and those matched to
    instances excluded by min_visib are ignored.
    Adds ``normals`` to each object of ``result.summary`` (and the mean over objects) and returns them.
    A ROI file whose normals are all zero comes from a model without a normals output (``predict``
    writes zeros then): its angle statistics are NaN (null in JSON, "-" in tables) with ``n_px`` 0,
    instead of every pixel counting as a 180-degree miss; the mask IoU is still computed.
    """
    from tqdm import tqdm

    from polarimetry.io import read_png, read_vector_exr

    angles: dict[int, list[np.ndarray]] = defaultdict(list)
    ious: dict[int, list[float]] = defaultdict(list)
    normal_cache: dict[tuple[int, int], np.ndarray] = {}
    matched = [r for r in result.instances if r.est_index >= 0]
    has_normals = bool(np.any(roi.normals))
    for r in tqdm(matched, desc="normals", unit="roi", disable=not progress):
        g, i = r.gt, r.est_index
        key = (g.scene_id, g.im_id)
        if key not in normal_cache:
            normal_cache.clear()  # instances come image by image: keep one image in memory
            path = frame_path(root, split, g.scene_id, "normal", g.im_id)
            normal_cache[key] = _read_or_error(read_vector_exr, path)
        n_img = normal_cache[key]
        m_path = instance_path(root, split, g.scene_id, "mask_visib", g.im_id, g.gt_id)
        m_img = _read_or_error(read_png, m_path)
        if m_img.shape[:2] != n_img.shape[:2]:
            raise EvalError(f"{m_path}: size {m_img.shape[:2]} differs from the normal map {n_img.shape[:2]}")
        m_img = m_img[..., 0] if m_img.ndim == 3 else m_img
        box = roi.roi_xyxy[i]
        n_gt = resample_nearest(n_img, box)
        m_gt = resample_nearest(m_img > 0, box, fill=False)
        if has_normals:
            angles[g.obj_id].append(metrics.angles_in_mask(roi.normals[i].astype(np.float64), n_gt, m_gt))
        ious[g.obj_id].append(metrics.mask_iou(roi.mask[i].astype(np.float32), m_gt))

    out: dict[int, dict] = {}
    for obj_id in result.objects:
        key = str(obj_id)
        if key not in result.summary["objects"]:
            continue
        a = np.concatenate(angles[obj_id]) if angles[obj_id] else np.zeros(0)
        stats = metrics.summarise_angles(a)
        stats["n_roi"] = len(ious[obj_id])
        stats["mask_iou_mean"] = _nanmean(ious[obj_id])
        out[obj_id] = stats
        result.summary["objects"][key]["normals"] = stats
    if out:
        keys = [k for k in next(iter(out.values())) if k not in ("n_px", "n_roi")]
        mean = {k: _nanmean([s[k] for s in out.values()]) for k in keys}
        mean["n_px"] = int(sum(s["n_px"] for s in out.values()))
        mean["n_roi"] = int(sum(s["n_roi"] for s in out.values()))
        result.summary["mean"]["normals"] = mean
    return out


def _read_or_error(reader, path: Path) -> np.ndarray:
    if not path.is_file():
        raise EvalError(f"{path}: not found (needed for the normal metrics of --roi)")
    try:
        return np.asarray(reader(path))
    except (OSError, ValueError) as e:
        raise EvalError(str(e) if str(path) in str(e) else f"{path}: {e}") from None
