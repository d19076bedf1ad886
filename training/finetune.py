"""S2P3 self-supervised fine-tuning of the student on unlabelled captures (``polar6d finetune``).

1. **Inputs only.** The captures are read through ``PoseDataset(labels=False)``: Stokes (``pol/`` or
   ``raw/`` with the sensor camera), ``scene_camera.json``, ``models/`` and the ROIs of a BOP
   detections JSON. No ``scene_gt*.json``, ``mask*/``, ``depth/``, ``normal/`` or ``nocs/`` is opened,
   and no hash is checked of a file that is not read. The ROI is the test-time one (pad 1.5 around the
   detection, no zoom-in), so the teacher's pseudo labels and the student see the same crop.
2. **Pseudo labels, once** (the teacher is frozen; ``RUN/pseudo_labels.pt``, reused on resume): per
   detection the teacher's pose, its mask and normals resampled to the input resolution, the
   silhouette rendered at its own pose and lambda_1 from their IoU (``selfsup``), and ``keep``: the
   pixels no *other* detection of the frame covers according to the teacher (its masks pasted into
   this crop) -- the occlusion handling of ``training.selfsup``. With ``pseudo_box_search`` the
   teacher also runs on six scaled and shifted crops of the detection (``BOX_SEARCH``) and the pose
   (and IoU) of the crop whose render best explains the teacher's own mask there is kept: a detection
   box that is off makes a poor crop, and the self-consistency tells which crop was good.
3. **Steps.** Student forward -> pose (``decode_pose``) -> silhouettes and normals rendered at that
   pose (``DiffRenderer``, one per object, batched over the object's crops) -> the weighted terms of
   ``FinetuneConfig`` -> Adam. Run folder and checkpoints as ``pretrain``'s (``metrics.jsonl``,
   ``tb/``, ``plots/``, ``checkpoints/last.pt``, ``checkpoints/best.pt`` = the last step: there are
   no labels to choose by; ``checkpoints/average.pt`` = the uniform average of the students of the
   run's final steps, ``average_last``); the checkpoints hold the student's config, so ``predict``
   reads them as a student.
"""

from __future__ import annotations

import copy
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from datagen.layout import atomic_write_bytes, atomic_write_with, to_json_bytes
from polar6d.errors import Polar6dError

from . import data as tdata
from . import selfsup
from .checkpoint import CheckpointError, resume_from, rng_state, save_checkpoint, set_rng_state
from .config import FinetuneConfig, to_dict
from .crops import scale_shift_box
from .losses import total_loss
from .modalities import assemble_inputs
from .predict import ROTATIONS, TRANSLATIONS, PoseSolver, decode_pose, load_model, roi_maps
from .runlog import plot_curves, write_metrics
from .trainer import DistInfo, lr_at, pick_device
from .weight_average import AVERAGE, WeightAverage, blend_into

__all__ = ["AVERAGE", "BOX_SEARCH", "Finetuner", "FinetuneError", "load_render_mesh"]

_RENDER_TERMS = ("mask", "normal", "physics", "aolp")  # the terms that need a render


class FinetuneError(Polar6dError):
    """An input of ``polar6d finetune`` that cannot be used (the key or file it names)."""


# The crops of finetune.pseudo_box_search, as (scale, shift x in box widths, shift y in box heights);
# the first is the detection's own. Picking the most self-consistent of them raised the share of right
# pseudo poses (ADD(-S) < 0.1 d) of the capture-like can from 15 to 19 % and of the bottle from 29 to
# 38 % (docs/selfsup.md, "the box search").
BOX_SEARCH = ((1.0, 0.0, 0.0), (0.85, 0.0, 0.0), (1.15, 0.0, 0.0), (1.0, 0.1, 0.0), (1.0, -0.1, 0.0),
              (1.0, 0.0, 0.1), (1.0, 0.0, -0.1))  # fmt: skip


class _Indexed(tdata.PoseDataset):
    """PoseDataset whose samples carry their index (to look their pseudo labels up)."""

    def __getitem__(self, i: int) -> dict:
        return {**super().__getitem__(i), "index": np.int64(i)}


def _moved(ds: _Indexed, scale: float, shift_x: float, shift_y: float) -> _Indexed:
    """``ds`` with every sample's box scaled and shifted (``crops.scale_shift_box``); ``ds`` itself for
    the identity."""
    if (scale, shift_x, shift_y) == (1.0, 0.0, 0.0):
        return ds
    out = copy.copy(ds)
    out.samples = [replace(r, bbox=scale_shift_box(r.bbox, scale, shift_x, shift_y)) for r in ds.samples]
    return out


def set_cpu_threads(n: int) -> None:
    """Use ``n`` CPU threads both for torch's operators and for Dr.Jit's kernels (the renderer): the
    two pools share the process, and ``finetune.threads`` limits the run as a whole."""
    import drjit as dr

    torch.set_num_threads(n)
    dr.set_thread_count(n)


def load_render_mesh(root: str | Path, obj_id: int):
    """(vertices mm (V, 3), faces (F, 3), vertex normals (V, 3)) of a dataset model, for a
    ``DiffRenderer``; a missing or unreadable file is a FinetuneError naming it."""
    from datagen.layout import read_model_mesh

    try:
        mesh = read_model_mesh(root, obj_id)
    except (FileNotFoundError, ValueError) as e:
        raise FinetuneError(f"{e} (the captures' models/ need it)") from None
    return np.asarray(mesh.vertices), np.asarray(mesh.faces), np.asarray(mesh.vertex_normals)


def _paste_into(mask_j: torch.Tensor, roi_j, roi_i, res: int) -> torch.Tensor:
    """Mask j (over ROI j's square) resampled onto crop i's pixel centres (bilinear, 0 outside).

    ROIs are (centre (2,), side) in full-image pixels; crop pixel u has its centre at
    c - s/2 + (u + 1/2) s / res (``training.crops``). Shape: mask_j (O, O) -> (res, res).
    """
    (ci, si), (cj, sj) = roi_i, roi_j
    u = (torch.arange(res, dtype=torch.float64) + 0.5) * si / res - si / 2
    gx = (ci[0] + u - cj[0]) / (sj / 2)
    gy = (ci[1] + u - cj[1]) / (sj / 2)
    grid = torch.stack(torch.meshgrid(gx, gy, indexing="xy"), -1)[None].float()  # (1, res, res, 2)
    return F.grid_sample(mask_j[None, None].float(), grid, align_corners=False)[0, 0]


class Finetuner:
    """Fine-tune a student on a split of unlabelled captures (module docstring).

    Args:
        teacher, student: checkpoint files (a ``pretrain`` teacher; a ``pretrain`` student, or the
            last.pt of an earlier fine-tuning to start from).
        data_root, split: the captures.
        detections: BOP detections JSON giving the ROIs.
        run_dir: the run folder (created); ``resume`` continues from its last.pt.
        cfg: the run's settings.
        source: "pol" or "raw" (``PoseDataset``).
    """

    def __init__(
        self,
        teacher: str | Path,
        student: str | Path,
        data_root: str | Path,
        split: str,
        detections: str | Path,
        run_dir: str | Path,
        cfg: FinetuneConfig | None = None,
        source: str = "pol",
        resume: bool = False,
        progress: bool = True,
    ):
        self.run_dir, self.ckpt_dir = Path(run_dir), Path(run_dir) / "checkpoints"
        self.data_root, self.progress = Path(data_root), progress
        last = self.ckpt_dir / "last.pt"
        state = resume_from(self.run_dir, resume)
        if state is not None and cfg is None:
            cfg = FinetuneConfig(**state["finetune"])
        self.cfg = cfg = cfg or FinetuneConfig()
        self.device = pick_device(cfg.device, DistInfo(), "finetune.device")
        if cfg.threads:
            set_cpu_threads(cfg.threads)

        self.teacher, self.tcfg, tck = load_model(teacher, self.device)
        if self.tcfg.model.kind != "teacher":
            raise CheckpointError(
                f"{teacher}: --teacher is a {self.tcfg.model.kind} checkpoint, not a teacher"
            )
        self.student, self.scfg, sck = load_model(student, self.device)
        if self.scfg.model.kind != "student":
            raise CheckpointError(
                f"{student}: --student is a {self.scfg.model.kind} checkpoint (model.kind), not a student"
            )
        self.obj_ids = [int(o) for o in tck["obj_ids"]]
        if sorted(int(o) for o in sck["obj_ids"]) != sorted(self.obj_ids):
            raise CheckpointError(
                f"{student}: student estimates obj_ids {sorted(sck['obj_ids'])}, the teacher {teacher} "
                f"{sorted(self.obj_ids)}"
            )
        if self.scfg.model.input_size != self.tcfg.model.input_size:
            raise CheckpointError(
                f"{student}: model.input_size {self.scfg.model.input_size} differs from the teacher's "
                f"{self.tcfg.model.input_size} (pseudo labels are made on the student's crops)"
            )
        self.res = self.scfg.model.input_size
        self.ds = self._dataset(teacher, detections, split, source)
        self.renderers = self._renderers()

        self.student.train()
        self.opt = torch.optim.Adam(self.student.parameters(), lr=cfg.lr)
        self.ema = None
        if cfg.ema_decay > 0:  # the mean teacher starts as the student it averages
            self.ema = copy.deepcopy(self.student).eval().requires_grad_(False)
        # the weight average of average.pt (finetune.average_last)
        self.average = (
            WeightAverage(self.student, cfg.steps, cfg.average_last) if cfg.average_last > 0 else None
        )
        self.step = 0
        if state is not None:
            try:
                self.student.load_state_dict(state["model"])
                self.opt.load_state_dict(state["optimizer"])
                if self.ema is not None:
                    self.ema.load_state_dict(state["ema"])
                if self.average is not None:
                    self.average.load_state_dict(state)
            except (RuntimeError, ValueError, KeyError) as e:
                raise CheckpointError(f"{last}: state does not fit the student ({e})") from e
            self.step = int(state["step"])
            set_rng_state(state["rng"])
        self.writer = None

    # ------------------------------------------------------------------------------------ inputs
    def _dataset(self, teacher, detections, split: str, source: str) -> _Indexed:
        from datagen.layout import read_models_info

        m = self.scfg.model
        dets = tdata.read_detections(detections)
        try:
            models = sorted(read_models_info(self.data_root))
        except FileNotFoundError as e:
            raise FinetuneError(str(e)) from e
        if set(self.obj_ids) - set(models):
            raise CheckpointError(
                f"{teacher}: teacher estimates obj_ids {self.obj_ids}, the captures in {self.data_root} have "
                f"models of {models}"
            )
        try:
            ds = _Indexed(
                self.data_root,
                split,
                modality=m.modality,
                input_res=m.input_size,
                output_res=m.output_size,
                train=False,
                source=source,
                boxes=detections,
                obj_ids=self.obj_ids,
                labels=False,
                min_score=self.cfg.min_score,
                best_per_object=self.cfg.best_per_object,
            )
        except FileNotFoundError as e:
            raise FinetuneError(str(e)) from e
        except ValueError as e:
            if isinstance(e, Polar6dError):
                raise
            raise FinetuneError(str(e)) from e
        frames = set(ds.reader.frames(split))
        missing = sorted(set(dets) - frames)
        if missing:
            s, i = missing[0]
            raise FinetuneError(
                f"{detections}: names {len(missing)} image(s) not in {self.data_root / split}, e.g. scene "
                f"{s} im {i}"
            )
        if len(ds) < self.cfg.batch_size:
            raise FinetuneError(
                f"{detections}: {len(ds)} detections of {split} score >= finetune.min_score "
                f"({self.cfg.min_score}) for the teacher's objects; finetune.batch_size needs "
                f"{self.cfg.batch_size}"
            )
        return ds

    def _renderers(self) -> dict:
        from .diffrender import DiffRenderer

        out = {}
        for oid in sorted({r.obj_id for r in self.ds.samples}):
            v, f, n = load_render_mesh(self.data_root, oid)
            out[oid] = DiffRenderer(v, f, n, spp=self.cfg.spp, device=self.device)
        return out

    def _render(self, R, t_m, K_crop, obj_id, seed: int):
        """Silhouettes / normals of a batch at poses (R, t_m), grouped by object (one renderer each).

        Shape: R (B, 3, 3), t_m (B, 3), K_crop (B, 3, 3), obj_id (B,) -> mask (B, r, r),
        normals (B, r, r, 3), interior (B, r, r)."""
        B, r = R.shape[0], self.res
        mask = torch.zeros(B, r, r, device=self.device)
        normals = torch.zeros(B, r, r, 3, device=self.device)
        interior = torch.zeros(B, r, r, dtype=torch.bool, device=self.device)
        parts = []
        for oid in torch.unique(obj_id).tolist():
            sel = torch.nonzero(obj_id == oid).reshape(-1)
            out = self.renderers[int(oid)].render(
                R[sel].float(), t_m[sel].float() * 1e3, K_crop[sel].float(), (r, r), seed=seed
            )
            parts.append((sel, out))
        for sel, out in parts:  # index_put keeps the autograd graph of every group
            mask = mask.index_put((sel,), out.mask)
            normals = normals.index_put((sel,), out.normals_cam)
            interior = interior.index_put((sel,), out.interior)
        return mask, normals, interior

    # ------------------------------------------------------------------------------- pseudo labels
    @torch.no_grad()
    def pseudo_labels(self) -> dict[str, torch.Tensor]:
        """The teacher's pseudo labels of every sample (module docstring, 2); cached in the run folder.

        Returns tensors indexed by sample: R (N, 3, 3), t_m (N, 3), mask (N, r, r) probability,
        normals (N, r, r, 3), keep (N, r, r) bool, iou (N,), lambda1 (N,), cover (N,)
        (``selfsup.mask_coverage``). lambda_1 is not cached: it is this run's mapping of the cached
        IoU (``iou_lo`` / ``iou_hi`` may differ from the run that made the cache).
        """
        pl = self._teacher_labels()
        pl["lambda1"] = selfsup.self_consistency_weight(pl["iou"], self.cfg.iou_lo, self.cfg.iou_hi)
        return pl

    @torch.no_grad()
    def _teacher_labels(self) -> dict[str, torch.Tensor]:
        """``pseudo_labels`` without lambda1: read from ``RUN/pseudo_labels.pt`` when it was made with
        this pose solver for these samples, else computed and written there."""
        path = self.run_dir / "pseudo_labels.pt"
        c = self.cfg
        # the pose solver the labels were made with: a cache from another setting is rebuilt
        solver_key = [ROTATIONS.index(c.pseudo_rotation), TRANSLATIONS.index(c.pseudo_translation)]
        solver_key.append(c.pseudo_template_min_score if c.pseudo_rotation != "net" else 0.0)
        solver_key.append(float(c.pseudo_box_search))
        if path.is_file():
            try:
                pl = torch.load(path, weights_only=True)
                made_with = pl.get("solver", torch.tensor([-1, -1])).tolist()
                same = int(pl["n"]) == len(self.ds) and made_with == solver_key
                if same and "cover" in pl:
                    return {k: v for k, v in pl.items() if k not in ("n", "solver", "lambda1")}
            except Exception as e:  # a broken cache is rebuilt, not trusted
                warnings.warn(f"{path}: unreadable ({type(e).__name__}); recomputing", stacklevel=2)
        solver = PoseSolver(
            self.data_root, self.ds.reader, self.ds.obj_ids, c.pseudo_rotation, c.pseudo_translation,
            template_min_score=c.pseudo_template_min_score, progress=self.progress,
        )  # fmt: skip
        crops = BOX_SEARCH if c.pseudo_box_search else BOX_SEARCH[:1]
        passes = [
            self._teacher_pass(_moved(self.ds, *crop), solver, f"pseudo labels {k + 1}/{len(crops)}")
            for k, crop in enumerate(crops)
        ]
        own = passes[0]  # the detection's crop: the one the student sees
        ious = torch.stack([p["iou"] for p in passes], 1)  # (N, crops)
        best = ious.argmax(1)  # the first of equals: the detection's own crop
        pick = torch.arange(len(best))
        pl = {k: own[k] for k in ("mask", "normals", "keep")}
        pl["R"] = torch.stack([p["R"] for p in passes], 1)[pick, best]
        pl["t_m"] = torch.stack([p["t_m"] for p in passes], 1)[pick, best]
        pl["iou"] = ious[pick, best]
        rendered = own["rendered"]
        if len(passes) > 1:  # the chosen pose's silhouette in the student's crop
            parts = []
            for j in torch.split(pick, 16):
                args = (pl["R"][j], pl["t_m"][j], own["K_crop"][j], own["obj_id"][j])
                parts.append(self._render(*(a.to(self.device) for a in args), seed=0)[0].cpu())
            rendered = torch.cat(parts) > 0.5
        pl["cover"] = selfsup.mask_coverage(own["mask"] > 0.5, rendered, own["keep"])
        self.run_dir.mkdir(parents=True, exist_ok=True)
        made_with = torch.tensor(solver_key, dtype=torch.float64)
        cache = {**pl, "n": torch.tensor(len(self.ds)), "solver": made_with}
        atomic_write_with(path, lambda tmp: torch.save(cache, tmp), suffix=".tmp")
        return pl

    def _teacher_pass(self, ds: _Indexed, solver: PoseSolver, desc: str) -> dict[str, torch.Tensor]:
        """The teacher on every crop of ``ds``: its pose (as predict would write it), mask and normals
        resampled to the input resolution, the silhouette rendered at its pose and their IoU over
        ``keep``. Shapes: R (N, 3, 3), t_m (N, 3), mask (N, r, r), normals (N, r, r, 3), rendered /
        keep (N, r, r) bool, iou (N,), K_crop (N, 3, 3), obj_id (N,)."""
        r, tm = self.res, self.tcfg.model
        loader = tdata.build_loader(ds, 16, shuffle=False, seed=0, epoch=0, num_workers=self.cfg.workers)
        it = loader
        if self.progress:
            from tqdm import tqdm

            it = tqdm(loader, desc=desc, unit="batch", dynamic_ncols=True)
        keys = ("R", "t_m", "mask", "normals", "rendered", "K_crop", "obj_id")
        rows: dict[str, list] = {k: [] for k in keys}
        rois, frames = [], []
        for raw in it:
            batch = assemble_inputs(raw, tm.modality, self.device)
            out = self.teacher(batch, batch["coords2d"], batch["obj_index"], batch["extent_m"])
            R, t_m = (a.to(self.device) for a in solver(out, batch))
            n, mask = (torch.from_numpy(a) for a in roi_maps(out, r))  # resampled as predict's ROI maps
            rendered, _, _ = self._render(R, t_m, batch["K_crop"], batch["obj_id"], seed=0)
            rows["R"].append(R.float().cpu())
            rows["t_m"].append(t_m.float().cpu())
            rows["mask"].append(mask)
            rows["normals"].append(n)
            rows["rendered"].append(rendered.cpu() > 0.5)
            rows["K_crop"].append(batch["K_crop"].cpu())
            rows["obj_id"].append(batch["obj_id"].cpu())
            rois += list(zip(batch["roi_center_px"].double().cpu(), batch["roi_size_px"].double().cpu()))
            frames += list(zip(batch["scene_id"].tolist(), batch["im_id"].tolist()))
        p = {k: torch.cat(v) for k, v in rows.items()}
        p["keep"] = self._keep(p["mask"], rois, frames)
        p["iou"] = selfsup.masked_iou(p["rendered"], p["mask"] > 0.5, p["keep"])
        return p

    def _keep(self, masks: torch.Tensor, rois: list, frames: list) -> torch.Tensor:
        """Pixels of each crop that no other detection of its frame covers (teacher mask > 0.5).

        Shape: masks (N, r, r) (each over its own ROI) -> (N, r, r) bool."""
        by_frame: dict[tuple, list[int]] = {}
        for i, f in enumerate(frames):
            by_frame.setdefault(f, []).append(i)
        keep = torch.ones_like(masks, dtype=torch.bool)
        for idx in by_frame.values():
            for i in idx:
                for j in idx:
                    if i != j:
                        keep[i] &= _paste_into(masks[j], rois[j], rois[i], self.res) <= 0.5
        return keep

    # --------------------------------------------------------------------------------------- step
    def losses(self, batch: dict, pl: dict[str, torch.Tensor], seed: int) -> dict[str, torch.Tensor]:
        """The per-sample terms with a non-zero weight (``training.selfsup``). -> {term: (B,)}."""
        c = self.cfg
        out = self.student(batch, batch["coords2d"], batch["obj_index"], batch["extent_m"])
        R, t_m = decode_pose(out, batch)
        R, t_m = R.float(), t_m.float()
        terms = {}
        if c.w_pseudo:
            R_ref, t_ref = pl["R"], pl["t_m"]
            if self.ema is not None:
                with torch.no_grad():
                    ema_out = self.ema(batch, batch["coords2d"], batch["obj_index"], batch["extent_m"])
                    R_ref, t_ref = (x.float() for x in decode_pose(ema_out, batch))
            if c.pseudo_loss == "disentangled":
                pm = selfsup.pose_disentangled(out, batch, R_ref, t_ref)
            else:
                pm = selfsup.pose_point_matching(
                    R,
                    t_m,
                    R_ref,
                    t_ref,
                    batch["model_points_m"],
                    batch["diameter_m"],
                    batch["sym_R"],
                    batch["sym_count"],
                )
            terms["pseudo"] = pm * (pl["lambda1"] if c.lambda_weighting else 1.0)
        if any(getattr(c, f"w_{k}") for k in _RENDER_TERMS):
            mask, normals, interior = self._render(R, t_m, batch["K_crop"], batch["obj_id"], seed)
            keep = pl["keep"]
            visible = pl["mask"] > 0.5
            use = interior & keep & visible & (batch["valid_in"][:, 0] > 0)
            rho = batch["dolp"][:, 0]
            geo_ok = (pl["cover"] >= c.geo_min_cover).to(mask.dtype)
            if c.w_mask:
                terms["mask"] = selfsup.mask_agreement(mask, pl["mask"], keep) * geo_ok
            if c.w_normal:
                terms["normal"] = selfsup.normal_agreement(normals, pl["normals"], use) * geo_ok
            K, eta = batch["K_crop"], batch["prior_eta"]
            pred = selfsup.predicted_polarisation(normals, K, eta) if c.w_physics or c.w_aolp else None
            if c.w_physics:
                terms["physics"] = selfsup.physics_dop(rho, normals, K, eta, use, predicted=pred)
            if c.w_aolp:
                phi = selfsup.measured_aolp(batch["aolp"])
                terms["aolp"] = selfsup.physics_aolp(phi, rho, normals, K, eta, use, predicted=pred)
        return terms

    def train_step(self, batch: dict, pl: dict[str, torch.Tensor]) -> dict[str, float]:
        c = self.cfg
        lr = lr_at(self.step, c.steps, c)
        for g in self.opt.param_groups:
            g["lr"] = lr
        self.student.train()
        terms = self.losses(batch, pl, seed=c.seed * 1_000_003 + self.step)
        loss, means = total_loss(terms, c)
        for k, v in means.items():
            if not torch.isfinite(v):
                ids = _sample_ids(batch)
                raise FinetuneError(
                    f"loss term '{k}' is not finite at step {self.step + 1} for samples {ids}"
                )
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        if self.ema is not None:
            blend_into(self.ema, self.student, c.ema_decay)
        if self.average is not None:
            self.average.update(self.student, self.step)
        self.step += 1
        return {
            "loss": float(loss.detach()),
            "lr": lr,
            **{f"loss_{k}": float(v.detach()) for k, v in means.items()},
        }

    # ---------------------------------------------------------------------------------------- run
    def state_dict(self) -> dict:
        return {
            "config": to_dict(self.scfg),
            "finetune": self.cfg.model_dump(mode="json"),
            "model": self.student.state_dict(),
            "optimizer": self.opt.state_dict(),
            "step": self.step,
            "obj_ids": list(self.obj_ids),
            "rng": rng_state(),
            **({"ema": self.ema.state_dict()} if self.ema is not None else {}),
            **(self.average.state_dict() if self.average is not None else {}),
        }

    def save(self, name: str) -> None:
        save_checkpoint(self.ckpt_dir / name, self.state_dict())

    def fit(self) -> dict:
        """Run to ``cfg.steps`` (resuming at ``self.step``); returns {step, last (the last step's
        metrics), pseudo_label_s, average (the path of average.pt, or None)}."""
        c = self.cfg
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.ckpt_dir.mkdir(exist_ok=True)
        t0 = time.perf_counter()
        pl_all = self.pseudo_labels()
        t_pl = time.perf_counter() - t0
        atomic_write_bytes(self.run_dir / "config.json", to_json_bytes(to_dict(self.scfg)))
        atomic_write_bytes(self.run_dir / "finetune.json", to_json_bytes(c.model_dump(mode="json")))
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(str(self.run_dir / "tb"))
        self._log({"pseudo_label_s": t_pl, "lambda1_mean": float(pl_all["lambda1"].mean())}, step=self.step)
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=c.steps, initial=self.step, desc="finetune", unit="step", dynamic_ncols=True)
        steps_per_epoch = len(self.ds) // c.batch_size
        last: dict = {}
        acc: dict[str, list[float]] = {}
        t_window, steps_window = time.perf_counter(), 0
        try:
            while self.step < c.steps:
                epoch, start = divmod(self.step, steps_per_epoch)
                loader = tdata.build_loader(
                    self.ds, c.batch_size, shuffle=True, seed=c.seed, epoch=epoch,
                    num_workers=c.workers, start_batch=start,
                )  # fmt: skip
                for raw in loader:
                    batch = assemble_inputs(raw, self.scfg.model.modality, self.device)
                    idx = batch["index"].long().cpu()
                    pl = {k: v[idx].to(self.device) for k, v in pl_all.items()}
                    last = self.train_step(batch, pl)
                    for k, v in last.items():
                        acc.setdefault(k, []).append(v)
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(loss=f"{last['loss']:.4f}")
                    steps_window += 1
                    if self.step % c.log_every == 0 or self.step == c.steps:
                        rec = {k: float(np.mean(v)) for k, v in acc.items()}
                        rec["s_per_step"] = (time.perf_counter() - t_window) / steps_window
                        self._log(rec, step=self.step)
                        acc, t_window, steps_window = {}, time.perf_counter(), 0
                    if self.step % c.ckpt_every == 0:
                        self.save("last.pt")
                    if self.step >= c.steps or (self.step % steps_per_epoch) == 0:
                        break
        except KeyboardInterrupt:
            self.save("last.pt")
            raise
        finally:
            if bar is not None:
                bar.close()
        self.save("last.pt")
        self.save("best.pt")  # no labels to choose by: the last step
        average = None
        if self.average is not None and self.average.n > 0:
            average = self.ckpt_dir / AVERAGE
            save_checkpoint(average, self.average.applied_to(self.state_dict()))
        self.writer.close()
        plot_curves(self.run_dir)
        return {"step": self.step, "last": last, "pseudo_label_s": t_pl, "average": average}

    def _log(self, rec: dict, step: int) -> None:
        write_metrics(self.run_dir, self.writer, {"step": step, **rec})


def _sample_ids(batch: dict) -> str:
    """'(scene s, im i)' of a batch's samples, for error messages."""
    return ", ".join(
        f"(scene {s}, im {i})" for s, i in zip(batch["scene_id"].tolist(), batch["im_id"].tolist())
    )
