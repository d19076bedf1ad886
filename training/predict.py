"""Inference with a teacher or student checkpoint: pose decoding, ADD(-S) errors, BOP CSV (+ ROI npz for a
teacher) writing.

Pose decoding: R_allo = GramSchmidt(rot6d); t = SITE^-1(dx, dy, z; the frame's K, the ROI, the
object's diameter); R_cam_obj = R_view(t) R_allo (``training.pose``). With ``rotation="template"``
(a teacher), R_allo is instead the best match of the predicted normals and mask in a bank of rendered
views of the model (``training.templates``); with ``rotation="aolp"``, whichever of the network's
rotation and the best distinct templates (ranked by the maps and the measured AoLP) explains the
measured AoLP best, refined by a few degrees (``aolp_rot6d``, ``training.aolp_refine``).
``PoseSolver`` holds these choices for ``predict`` and for ``finetune``'s pseudo labels.
With ``translation="box"``, t is then fitted to the input
box at R_allo (``training.boxfit``), SITE's t where the fit is refused. The CSV holds R_cam_obj
row-major and t in mm; the ROI npz the predicted normals and mask probability resampled to 64 x 64
over the ROI square. A checkpoint estimates the objects it was trained on (``obj_ids``), which may
be some of the dataset's: rows are written for those only.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from eval.metrics import ad
from eval.results import ROI_SIZE, PoseEstimate, roi_npz_path, write_bop_results, write_roi_npz

from . import data as tdata
from .boxfit import FIT_KINDS, BoxFitConfig, fit_translation_to_box, model_hulls_m
from .checkpoint import CheckpointError, load_checkpoint
from .config import from_dict
from .modalities import assemble_inputs
from .models import build_model
from .pose import allo_to_ego, matrix_to_rot6d, rot6d_to_matrix, site_decode


def decode_pose(out: dict, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """Network outputs -> egocentric (R_cam_obj, t_cam_obj_m), float64.

    Shape: out rot6d (B, 6), site (B, 3); batch K (B, 3, 3) (the full frame's), roi_center_px (B, 2),
    roi_size_px (B,), diameter_m (B,) -> R (B, 3, 3), t_m (B, 3).
    """
    f64 = torch.float64
    R_allo = rot6d_to_matrix(out["rot6d"].to(f64))
    t_m = site_decode(
        out["site"].to(f64),
        batch["K"].to(f64),
        batch["roi_center_px"].to(f64),
        batch["roi_size_px"].to(f64),
        batch["diameter_m"].to(f64),
    )
    return allo_to_ego(R_allo, t_m), t_m


TRANSLATIONS = ("site", "box")
ROTATIONS = ("net", "template", "aolp")
# below this match score the network's rotation is kept: the plateau of benchmarks/templates.py --gate
# on make teacher-cpu's val split (0.4-0.5; thin objects' masks score 0.2-0.25 and match badly)
TEMPLATE_MIN_SCORE = 0.45
# rotation="aolp": template candidates per crop and their least separation (training.aolp_refine)
AOLP_CANDIDATES = 24
AOLP_MIN_SEP_DEG = 15.0
# then the best two are refined locally (aolp_refine.refine_locally) in steps of 5, 2.5 and 1.25 deg
AOLP_REFINE_TOP = 2
AOLP_REFINE_STEPS_DEG = (5.0, 2.5, 1.25)


def template_banks(
    data_root: str | Path,
    obj_ids: list[int],
    views: tuple[int, int] | None = None,
    progress: bool = True,
    cache: bool = True,
) -> dict:
    """{obj_id: ``training.templates.TemplateBank``} of the dataset's models (the PLY's normals, as the
    renderer and the dataset's normal maps use); ``views``: (view directions, in-plane angles), None:
    ``training.templates.DEFAULT_VIEWS``; ``cache``: read and keep them in the user's cache
    (``training.template_cache``), else ray cast them anew."""
    from datagen.layout import read_models_info

    from .finetune import load_render_mesh  # lazy: finetune imports this module
    from .template_cache import cached_bank
    from .templates import DEFAULT_VIEWS

    info = read_models_info(data_root)
    banks, bar = {}, None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(obj_ids), desc="template banks", unit="object", dynamic_ncols=True)
    for oid in obj_ids:
        v, f, n = load_render_mesh(data_root, oid)
        diameter = float(info[oid]["diameter"])
        banks[oid] = cached_bank(v, f, n, diameter, *(views or DEFAULT_VIEWS), cache=cache)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return banks


def _match_inputs(batch: dict, t_site_m: torch.Tensor):
    """The template matcher's per-crop inputs: ROI squares (B, 4), full-frame K (B, 3, 3), the input
    translation in mm (B, 3), obj ids (B,); numpy float64."""
    c, s = batch["roi_center_px"].double().cpu().numpy(), batch["roi_size_px"].double().cpu().numpy()
    roi = np.concatenate([c - s[:, None] / 2, c + s[:, None] / 2], 1)
    t_mm = t_site_m.detach().double().cpu().numpy() * 1e3
    return roi, batch["K"].double().cpu().numpy(), t_mm, batch["obj_id"].cpu().numpy()


def template_rot6d(
    maps: tuple[np.ndarray, np.ndarray],
    batch: dict,
    t_site_m: torch.Tensor,
    banks: dict,
    return_scores: bool = False,
):
    """Each crop's best template (``training.templates``) as rot6d, matched with its ROI maps (``roi_maps``
    of the network's output: its predicted normals and mask) at the SITE translation.

    Shape: maps (normals (B, R, R, 3), mask (B, R, R)); batch K (B, 3, 3), roi_center_px (B, 2),
    roi_size_px (B,), obj_id (B,); t_site_m (B, 3) -> rot6d (B, 6) float32 (allocentric), and with
    ``return_scores`` the match scores (B,) float64.
    """
    from .templates import match_rotations

    normals, mask = maps
    roi, K, t_mm, obj = _match_inputs(batch, t_site_m)
    R_allo, scores = np.zeros((len(obj), 3, 3)), np.zeros(len(obj))
    for oid in np.unique(obj):
        i = np.flatnonzero(obj == oid)
        R_allo[i], scores[i] = match_rotations(banks[int(oid)], mask[i], normals[i], roi[i], K[i], t_mm[i])
    rot6d = matrix_to_rot6d(torch.from_numpy(R_allo)).float()
    return (rot6d, scores) if return_scores else rot6d


def aolp_rot6d(
    maps: tuple[np.ndarray, np.ndarray],
    batch: dict,
    out: dict,
    t_site_m: torch.Tensor,
    banks: dict,
    banks_aolp: dict,
    renderers: dict,
    hulls_m: dict[int, np.ndarray],
    box_fit: BoxFitConfig,
    min_score: float,
    k: int = AOLP_CANDIDATES,
    min_sep_deg: float = AOLP_MIN_SEP_DEG,
    refine_top: int = AOLP_REFINE_TOP,
    refine_steps_deg: tuple[float, ...] = AOLP_REFINE_STEPS_DEG,
):
    """``rotation="aolp"``: the network's rotation and the k best mutually separated templates
    (``training.templates.match_candidates``) of each crop, the one with the lowest AoLP term chosen
    (``training.aolp_refine``). The templates are ranked by the maps' score plus the measured AoLP's
    agreement with theirs (``match_candidates``' ``polar``; ``banks_aolp`` {obj_id: ``bank_aolp``}), so
    the candidates hold the turns that the maps cannot tell apart. Each candidate is scored at the
    translation fitted to the input box at its own rotation (``training.boxfit``; SITE's where the fit is
    refused): the term compares pixels, and SITE's few-pixel and ~5 % depth errors misplace the handle a
    candidate is judged by. The ``refine_top`` best are then refined by coordinate descent in steps of
    ``refine_steps_deg`` (``aolp_refine.refine_locally``; (): the best candidate as it is). Crops whose
    candidates' best map score is below ``min_score`` keep the network's rotation (their maps match no
    view).

    Shape: as ``template_rot6d``; out rot6d (B, 6); renderers {obj_id: DiffRenderer}; hulls_m, box_fit
    as ``box_translation`` -> rot6d (B, 6) float32 (allocentric), chosen from (B,) int64 (-1: the
    network's, j: template candidate j; refined or not).
    """
    from .aolp_refine import aolp_costs, refine_locally
    from .pose import view_rotation
    from .selfsup import measured_dolp
    from .templates import match_candidates

    normals, mask = maps
    roi, K, t_mm, obj = _match_inputs(batch, t_site_m)
    R_net = rot6d_to_matrix(out["rot6d"].detach().double().cpu()).numpy()
    R_allo, chosen = R_net.copy(), np.full(len(obj), -1, np.int64)
    aolp_cs = batch["aolp"].float().cpu()
    weight = measured_dolp(batch["stokes"]).cpu() * (batch["valid_in"][:, 0].float().cpu() > 0)
    for oid in np.unique(obj):
        i = np.flatnonzero(obj == oid)
        polar = (banks_aolp[int(oid)], aolp_cs[i], weight[i])
        cands, scores = match_candidates(
            banks[int(oid)], mask[i], normals[i], roi[i], K[i], t_mm[i], k, min_sep_deg, polar=polar
        )
        for c, b in enumerate(i):
            if scores[c].max() < min_score:
                continue
            allo = np.concatenate([R_net[b][None], cands[c]])  # (1 + k, 3, 3)
            box, wh = batch["box_xywh"][b].tolist(), tuple(int(v) for v in batch["image_wh"][b])

            def cost_of(R_a: np.ndarray, b=int(b), oid=int(oid), box=box, wh=wh) -> np.ndarray:
                t_fit = np.stack(
                    [
                        fit_translation_to_box(Ra, t_mm[b] / 1e3, box, hulls_m[oid], K[b], box_fit, wh)[0]
                        for Ra in R_a
                    ]
                )
                R_cam = torch.from_numpy(view_rotation(torch.from_numpy(t_fit)).numpy() @ R_a)
                return aolp_costs(renderers[oid], R_cam, torch.from_numpy(t_fit * 1e3), batch, b).numpy()

            cost = cost_of(allo)
            R_allo[b], _, j = refine_locally(cost_of, allo, cost, refine_top, refine_steps_deg)
            chosen[b] = j - 1
    return matrix_to_rot6d(torch.from_numpy(R_allo)).float(), chosen


def box_translation(
    out: dict, batch: dict, t_site_m: torch.Tensor, hulls_m: dict[int, np.ndarray], cfg: BoxFitConfig
) -> tuple[torch.Tensor, torch.Tensor, list[str]]:
    """Translations fitted to each sample's input box at its predicted allocentric rotation, and the
    egocentric rotations that follow them (``training.boxfit``).

    Shape: out rot6d (B, 6); batch box_xywh (B, 4), image_wh (B, 2), K (B, 3, 3), obj_id (B,);
    t_site_m (B, 3); hulls_m {obj_id: (H, 3) metres} -> R (B, 3, 3), t_m (B, 3) float64, kinds (B,) of
    ``FIT_KINDS``.
    """
    R_allo = rot6d_to_matrix(out["rot6d"].detach().to(torch.float64)).cpu()
    t_out, kinds = t_site_m.detach().cpu().to(torch.float64).clone(), []
    for i in range(R_allo.shape[0]):
        t_i, kind = fit_translation_to_box(
            R_allo[i].numpy(),
            t_out[i].numpy(),
            batch["box_xywh"][i].tolist(),
            hulls_m[int(batch["obj_id"][i])],
            batch["K"][i].double().cpu().numpy(),
            cfg,
            image_wh=tuple(int(v) for v in batch["image_wh"][i]),
        )
        t_out[i] = torch.from_numpy(t_i)
        kinds.append(kind)
    return allo_to_ego(R_allo, t_out), t_out, kinds


def check_pose_choices(rotation: str, translation: str) -> None:
    """ValueError naming the argument unless rotation is in ``ROTATIONS`` and translation in
    ``TRANSLATIONS``."""
    if translation not in TRANSLATIONS:
        raise ValueError(f"translation: must be one of {TRANSLATIONS}, got {translation!r}")
    if rotation not in ROTATIONS:
        raise ValueError(f"rotation: must be one of {ROTATIONS}, got {rotation!r}")


class PoseSolver:
    """A network's output -> pose by ``predict``'s ``rotation`` and ``translation`` choices (module
    docstring), with what they need built once: the template banks and their AoLP features, the
    candidates' renderers, the models' hulls. ``predict``'s loop and ``finetune``'s pseudo labels both
    call it, so a pseudo label is exactly what ``predict`` would write.

    ``counts``: {"translation": {kind: n} (``FIT_KINDS``, "box" only), "template": n (crops whose
    rotation came from a template)}.
    """

    def __init__(
        self,
        data_root: str | Path,
        reader,
        obj_ids: list[int],
        rotation: str = "net",
        translation: str = "site",
        box_fit: BoxFitConfig | None = None,
        template_views: tuple[int, int] | None = None,
        template_min_score: float = TEMPLATE_MIN_SCORE,
        progress: bool = True,
    ):
        check_pose_choices(rotation, translation)
        self.rotation, self.translation = rotation, translation
        self.box_fit, self.template_min_score = box_fit or BoxFitConfig(), float(template_min_score)
        need_hulls = translation == "box" or rotation == "aolp"
        self.hulls_m = model_hulls_m(reader, obj_ids) if need_hulls else {}  # metres, as the network's t
        with_templates = rotation in ("template", "aolp")
        self.banks = template_banks(data_root, obj_ids, template_views, progress) if with_templates else {}
        self.renderers, self.banks_aolp = {}, {}
        if rotation == "aolp":
            from .aolp_refine import AOLP_SPP
            from .diffrender import DiffRenderer
            from .finetune import load_render_mesh  # lazy: finetune imports this module
            from .templates import bank_aolp

            self.renderers = {o: DiffRenderer(*load_render_mesh(data_root, o), spp=AOLP_SPP) for o in obj_ids}
            self.banks_aolp = {o: bank_aolp(self.banks[o]) for o in obj_ids}
        self.counts = {"translation": dict.fromkeys(FIT_KINDS, 0), "template": 0}

    def __call__(self, out: dict, batch: dict, maps=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Shape: out, batch as ``decode_pose`` (+ out normals, mask for "template" / "aolp"; batch
        box_xywh, image_wh for "box" / "aolp"; aolp, stokes, valid_in, K_crop, prior_eta for "aolp");
        maps: ``roi_maps(out)`` if the caller has them already (computed here when needed)
        -> R_cam_obj (B, 3, 3), t_cam_obj_m (B, 3) float64."""
        R, t_m = decode_pose(out, batch)
        if self.rotation != "net":
            maps = roi_maps(out) if maps is None else maps
            if self.rotation == "template":  # the network's rotation where the best template scores low
                rot6d, score = template_rot6d(maps, batch, t_m, self.banks, return_scores=True)
                use = torch.from_numpy(score >= self.template_min_score).to(out["rot6d"].device)
                rot6d = torch.where(use[:, None], rot6d.to(out["rot6d"].device), out["rot6d"].float())
            else:  # the network's or a template's rotation, whichever fits the AoLP best
                rot6d, chosen = aolp_rot6d(
                    maps, batch, out, t_m, self.banks, self.banks_aolp, self.renderers, self.hulls_m,
                    self.box_fit, self.template_min_score,
                )  # fmt: skip
                rot6d, use = rot6d.to(out["rot6d"].device), torch.from_numpy(chosen >= 0)
            out = {**out, "rot6d": rot6d}
            R, t_m = decode_pose(out, batch)
            self.counts["template"] += int(use.sum())
        if self.translation == "box":
            R, t_m, kinds = box_translation(out, batch, t_m, self.hulls_m, self.box_fit)
            for k in kinds:
                self.counts["translation"][k] += 1
        return R, t_m


def pose_errors(R: torch.Tensor, t_m: torch.Tensor, batch: dict) -> np.ndarray:
    """ADD (ADD-S for objects with symmetries, sym_count > 1) in metres per sample. Shape: -> (B,)."""
    out = []
    for i in range(R.shape[0]):
        pts = batch["model_points_m"][i].detach().cpu().double().numpy()
        sym = int(batch["sym_count"][i]) > 1
        out.append(
            ad(
                R[i].detach().cpu().numpy(),
                t_m[i].detach().cpu().numpy(),
                batch["R_cam_obj"][i].detach().cpu().double().numpy(),
                batch["t_cam_obj_m"][i].detach().cpu().double().numpy(),
                pts,
                sym,
            )
        )
    return np.asarray(out)


def roi_maps(out: dict, size: int = ROI_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """Predicted normals (unit, camera frame) and mask probability resampled to size x size (bilinear).

    Shape: out normals (B, 3, O, O) (zeros when the model has no normal head), mask (B, 1, O, O)
    -> normals (B, size, size, 3) float32, mask (B, size, size) float32.
    """
    mask = F.interpolate(out["mask"].float(), size=(size, size), mode="bilinear", align_corners=False)
    if "normals" in out:
        n = F.interpolate(out["normals"].float(), size=(size, size), mode="bilinear", align_corners=False)
        n = F.normalize(n, dim=1, eps=1e-6)
    else:
        n = torch.zeros(mask.shape[0], 3, size, size)
    return n.permute(0, 2, 3, 1).cpu().numpy(), mask[:, 0].cpu().numpy()


def check_site_statistics(path: str | Path, ckpt: dict) -> None:
    """Reject (CheckpointError, one line naming the file) a checkpoint from before the focal-independent
    SITE target: it lacks the SITE statistics (``pnp.site_mean``) and its ``obj_ids``."""
    if not any(k.endswith("site_mean") for k in ckpt["model"]) or "obj_ids" not in ckpt:
        raise CheckpointError(
            f"{path}: checkpoint has no SITE statistics (pnp.site_mean, obj_ids): it predates the "
            "focal-independent depth target and cannot be decoded; retrain it"
        )


def load_model(checkpoint: str | Path, device: torch.device):
    """(model in eval mode, PretrainConfig, checkpoint dict) from a checkpoint file.

    Checkpoints from before the focal-independent SITE target (no ``pnp.site_mean`` / ``obj_ids``)
    are rejected: their depth output means something else.
    """
    ckpt = load_checkpoint(checkpoint)
    check_site_statistics(checkpoint, ckpt)
    cfg = from_dict(ckpt["config"])
    model = build_model(cfg.model, load_pretrained=False)  # weights come from the checkpoint
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as e:
        raise CheckpointError(f"{checkpoint}: state does not fit the model ({e})") from e
    return model.to(device).eval(), cfg, ckpt


def _objects_in(data_root: str | Path, obj_ids: list[int], checkpoint: str | Path) -> list[int]:
    """The checkpoint's objects, checked to be among the dataset's models (rows are written only for them)."""
    from datagen.layout import read_models_info

    missing = sorted(set(obj_ids) - set(read_models_info(data_root)))
    if missing:
        raise ValueError(
            f"{data_root}: checkpoint {checkpoint} estimates obj_ids {obj_ids}, but {missing} are not among "
            "the dataset's models"
        )
    return obj_ids


@torch.no_grad()
def predict(
    checkpoint: str | Path,
    data_root: str | Path,
    split: str,
    out_csv: str | Path,
    detections: str | Path | None = None,
    device: str = "cpu",
    batch_size: int = 16,
    workers: int = 0,
    progress: bool = True,
    source: str = "pol",
    min_score: float = 0.0,
    best_per_object: bool = False,
    labels: bool = True,
    translation: str = "site",
    box_fit: BoxFitConfig | None = None,
    report: dict | None = None,
    rotation: str = "net",
    template_views: tuple[int, int] | None = None,
    template_min_score: float = TEMPLATE_MIN_SCORE,
) -> int:
    """Run a checkpoint over a split (GT boxes, or detections when given); write the CSV and, for a
    teacher (a model that predicts masks and normals), the ROI npz beside it. ``labels=False``: open
    no label file (detections required), as ``PoseDataset``. ``translation``: "site" (the network's)
    or "box" (fitted to the input box, ``box_translation``). ``rotation``: "net" (the network's) or
    "template" (a teacher's maps matched to rendered views, ``template_rot6d``, where the match scores at
    least ``template_min_score``, else the network's; ``template_views``: the bank's view directions and
    in-plane angles) or "aolp" (``aolp_rot6d``, with the same gate). ``report``, when given, receives
    ``translation`` {kind: count} (``FIT_KINDS``, "box" only) and ``rotation`` {"template", "net"}
    counts ("template" only).

    Returns the number of estimates written. The files are written atomically after all
    predictions succeeded, so a failure leaves no partial output.
    """
    check_pose_choices(rotation, translation)  # before the checkpoint is loaded
    dev = torch.device(device)
    model, cfg, ckpt = load_model(checkpoint, dev)
    m = cfg.model
    if rotation in ("template", "aolp") and m.kind != "teacher":
        raise CheckpointError(
            f"{checkpoint}: rotation '{rotation}' matches a teacher's predicted normals and mask; this "
            f"checkpoint is a {m.kind}, which predicts the pose only"
        )
    obj_ids = [int(o) for o in ckpt["obj_ids"]]
    ds = tdata.PoseDataset(
        data_root,
        split,
        modality=m.modality,
        input_res=m.input_size,
        output_res=m.output_size,
        train=False,
        boxes="gt" if detections is None else detections,
        obj_ids=_objects_in(data_root, obj_ids, checkpoint),
        source=source,
        min_score=min_score,
        best_per_object=best_per_object,
        labels=labels,
    )
    loader = tdata.build_loader(ds, batch_size, shuffle=False, seed=0, epoch=0, num_workers=workers)
    solver = PoseSolver(
        data_root, ds.reader, obj_ids, rotation, translation, box_fit, template_views, template_min_score,
        progress,
    )  # fmt: skip
    with_maps = m.kind == "teacher"  # a student predicts the pose only
    est, rois, normals, masks = [], [], [], []
    it = loader
    if progress:
        from tqdm import tqdm

        it = tqdm(loader, desc="predict", unit="batch", dynamic_ncols=True)
    for raw in it:
        t0 = time.perf_counter()
        batch = assemble_inputs(raw, m.modality, dev)
        out = model(batch, batch["coords2d"], batch["obj_index"], batch["extent_m"])
        maps = roi_maps(out) if with_maps else None  # the teacher's: written to the npz and matched
        R, t_m = solver(out, batch, maps)
        dt = (time.perf_counter() - t0) / R.shape[0]
        score = batch.get("score", torch.ones(R.shape[0]))
        c, s = batch["roi_center_px"].double().cpu(), batch["roi_size_px"].double().cpu()
        for i in range(R.shape[0]):
            oid = int(batch["obj_id"][i])
            est.append(
                PoseEstimate(
                    int(batch["scene_id"][i]),
                    int(batch["im_id"][i]),
                    oid,
                    float(score[i]),
                    R[i].cpu().numpy(),
                    t_m[i].cpu().numpy() * 1e3,
                    dt,
                )
            )
            half = 0.5 * float(s[i])
            rois.append(
                [float(c[i, 0]) - half, float(c[i, 1]) - half, float(c[i, 0]) + half, float(c[i, 1]) + half]
            )
            if maps is not None:
                normals.append(maps[0][i])
                masks.append(maps[1][i])
    if report is not None and translation == "box":
        report["translation"] = solver.counts["translation"]
    if report is not None and rotation != "net":
        n_template = solver.counts["template"]
        report["rotation"] = {"template": n_template, "net": len(est) - n_template}
    out_csv = Path(out_csv)
    if not with_maps:  # poses only: no ROI maps to score (evaluate --roi names the missing file)
        roi_npz_path(out_csv).unlink(missing_ok=True)  # a stale one would be scored with these poses
        write_bop_results(out_csv, est)
        return len(est)
    z = np.zeros((0, ROI_SIZE, ROI_SIZE))
    write_roi_npz(
        roi_npz_path(out_csv),
        [e.scene_id for e in est],
        [e.im_id for e in est],
        [e.obj_id for e in est],
        np.asarray(rois, np.float32).reshape(-1, 4),
        np.stack(normals) if normals else np.zeros((0, ROI_SIZE, ROI_SIZE, 3)),
        np.stack(masks) if masks else z,
    )
    write_bop_results(out_csv, est)
    return len(est)
