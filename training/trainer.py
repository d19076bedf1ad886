"""The supervised teacher training loop: schedule, AMP (GPU only), checkpoints, exact resume, DDP, logs.

One process per device; under ``torchrun`` each rank trains on its shard of every global batch
(``train.batch_size`` is the global batch, split evenly) and DDP averages the gradients, so with
GroupNorm (or SyncBatchNorm on GPU) a 2-rank run takes the same steps as a 1-process run.
Rank 0 alone writes logs and checkpoints.

Exact resume: the data order is a pure function of (seed, epoch) and each sample's augmentation of
(seed, epoch, index) (``training.data``), the lr is a pure function of the step, and the checkpoint
holds model / optimiser / grad-scaler / RNG states plus the position inside the epoch. Resuming
restarts the epoch's sampler at that position, so an interrupted + resumed run takes the same steps
as an uninterrupted one.

Run directory: ``config.json`` (resolved), ``metrics.jsonl`` (one line per logged step),
``tb/`` (TensorBoard), ``checkpoints/last.pt`` and ``checkpoints/best.pt`` (and, with
``train.head_refit_steps``, ``checkpoints/refit.pt`` with its caches ``refit_maps.pt`` / ``refit_last.pt``;
with ``train.average_last``, ``checkpoints/average.pt``: the weights averaged over the final steps,
``training.weight_average``).

``best.pt``: with a ``val`` split, the highest validation ADD(-S) recall (ties broken by the lower mean
ADD(-S) error); without one, the lowest training loss averaged over the last ``loss_window`` steps.
Each logged step also records ``grad_{pnp,dec}_{term}``: the norm of the gradient of each weighted
loss term with respect to what the terms share (the Patch-PnP convolutions, the decoder output),
so that whether a term swamps the others is measured, not guessed.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from datagen.layout import atomic_write_bytes, atomic_write_with, read_models_info, to_json_bytes

from . import data as tdata
from .checkpoint import (
    CheckpointError,
    check_compatible,
    load_checkpoint,
    load_weights_only,
    resume_from,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from .config import FinetuneConfig, OptimConfig, PretrainConfig, to_dict
from .head_refit import (
    CACHE_FIELDS,
    REFIT_MODEL_POINTS,
    HeadRefit,
    cache_maps,
    head_inputs,
    new_head,
)
from .input_cache import CachedDraws
from .losses import check_finite, supervised_losses, total_loss
from .modalities import assemble_inputs
from .models import build_model
from .models.heads import batch_box_features
from .predict import check_site_statistics, decode_pose, pose_errors
from .runlog import plot_curves, write_metrics
from .sensor_aug import camera_model
from .weight_average import AVERAGE, WeightAverage

# best.pt without a val split: the training loss averaged over this many last steps
LOSS_WINDOW = 50


def lr_at(step: int, total_steps: int, cfg: OptimConfig | FinetuneConfig) -> float:
    """Learning rate of optimiser step ``step`` (0-based): linear warm-up from 1 % (capped at a fifth of
    the run) then constant, cosine to ``final_lr_ratio`` or x ``gamma`` at each milestone fraction
    (``cfg.schedule``)."""
    warm = min(cfg.warmup_steps, total_steps // 5)
    if step < warm:
        return cfg.lr * (0.01 + 0.99 * step / warm)
    if cfg.schedule == "constant":
        return cfg.lr
    if cfg.schedule == "cosine":
        p = min(1.0, (step - warm) / max(1, total_steps - warm))
        return cfg.lr * (cfg.final_lr_ratio + (1 - cfg.final_lr_ratio) * 0.5 * (1 + math.cos(math.pi * p)))
    return cfg.lr * cfg.gamma ** sum(step >= m * total_steps for m in cfg.milestones)


@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device_kind: str) -> DistInfo:
    """Join the torchrun process group when WORLD_SIZE > 1 (gloo on CPU, nccl on GPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo")
    return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def device_kind(name: str) -> str:
    """'cuda' or 'cpu' for a config's device setting (cpu | cuda | auto = cuda when available)."""
    return "cuda" if name == "cuda" or (name == "auto" and torch.cuda.is_available()) else "cpu"


def pick_device(name: str, info: DistInfo, key: str = "train.device") -> torch.device:
    """The torch device of a device setting (``device_kind``), this process's GPU under torchrun;
    a ValueError naming ``key`` when cuda is asked for and there is none."""
    if device_kind(name) == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"{key}: cuda requested but no GPU is available")
        torch.cuda.set_device(info.local_rank)
        return torch.device("cuda", info.local_rank)
    return torch.device("cpu")


class Trainer:
    """Train the PPP-Net teacher on ``data_root`` into ``run_dir`` (see the module docstring).

    ``stop_after``: stop (with a checkpoint) after this many optimiser steps in total without
    changing the schedule: the test hook for an interrupted run.
    """

    def __init__(
        self,
        cfg: PretrainConfig,
        data_root: str | Path,
        run_dir: str | Path,
        resume: bool = False,
        stop_after: int | None = None,
        progress: bool = True,
    ):
        self.data_root, self.run_dir = Path(data_root), Path(run_dir)
        self.ckpt_dir = self.run_dir / "checkpoints"
        self.stop_after, self.progress = stop_after, progress
        last = self.ckpt_dir / "last.pt"
        self.resume_state = resume_from(self.run_dir, resume)
        if self.resume_state is not None:
            check_site_statistics(last, self.resume_state)
        t = cfg.train
        self.dist = init_distributed(device_kind(t.device))
        self.device = pick_device(t.device, self.dist)
        if t.threads:
            torch.set_num_threads(t.threads)
        if t.batch_size % self.dist.world:
            raise ValueError(
                f"train.batch_size: {t.batch_size} is not divisible by the {self.dist.world} ranks"
            )

        if not (self.data_root / t.train_split).is_dir():
            raise FileNotFoundError(
                f"{self.data_root / t.train_split}: training split '{t.train_split}' not found"
            )
        ds_kw = dict(
            modality=cfg.model.modality,
            input_res=cfg.model.input_size,
            output_res=cfg.model.output_size,
            source=t.source,
        )
        self.train_set = tdata.PoseDataset(
            self.data_root,
            t.train_split,
            train=True,
            seed=t.seed,
            augment=bool(t.augment),
            obj_ids=t.objects,
            n_model_points=t.model_points,
            p_sensor=t.sensor,
            sensor_camera=camera_model(t.sensor_camera),
            **ds_kw,
        )
        self.cached: CachedDraws | None = None  # train.cache_draws: built when fit() starts
        self.obj_ids = list(self.train_set.obj_ids)
        cfg.model.num_classes = len(self.obj_ids)  # validated on assignment
        self.cfg = cfg
        if self.resume_state is not None:
            check_compatible(last, self.resume_state["config"], to_dict(self.cfg))
            if list(self.resume_state.get("obj_ids", [])) != self.obj_ids:
                got = self.resume_state.get("obj_ids")
                raise CheckpointError(f"{last}: checkpoint objects {got} vs requested {self.obj_ids}")
        self.val_set = None
        if t.val_split and (self.data_root / t.val_split).is_dir():
            self.val_set = tdata.PoseDataset(
                self.data_root, t.val_split, train=False, seed=t.seed, obj_ids=self.obj_ids, **ds_kw
            )
        self.local_batch = t.batch_size // self.dist.world
        self.steps_per_epoch = len(self.train_set) // t.batch_size
        if self.steps_per_epoch < 1:
            raise ValueError(
                f"train.batch_size: {t.batch_size} exceeds the {len(self.train_set)} training samples of "
                f"{self.data_root / t.train_split}"
            )
        self.total_steps = t.max_steps or t.epochs * self.steps_per_epoch

        # on resume the weights come from last.pt: do not re-read (or require) the pretrained file
        self.model = build_model(self.cfg.model, seed=t.seed, load_pretrained=self.resume_state is None)
        # SITE's per-class offset = the training targets' mean (saved in the checkpoint's model state)
        self.model.set_site_mean(torch.from_numpy(self.train_set.site_statistics()))
        if t.init and self.resume_state is None:
            self._init_from(Path(t.init))
        self.model = self.model.to(self.device)
        if self.dist.world > 1 and self.device.type == "cuda" and self.cfg.model.norm == "batch":
            self.model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(self.model)
        self.opt = torch.optim.Adam(
            self.model.parameters(), lr=self.cfg.optim.lr, weight_decay=self.cfg.optim.weight_decay
        )
        self.amp_dtype = None
        if t.amp and self.device.type == "cuda":
            self.amp_dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp_dtype == torch.float16)
        self.step, self.epoch, self.epoch_step, self.best = 0, 0, 0, None
        self.loss_window = LOSS_WINDOW
        self.recent_losses: list[float] = []  # the last loss_window training losses (best.pt without val)
        self.validated_step: int | None = None  # the step best.pt's criterion last ran at (saved)
        self.average = None  # train.average_last: checkpoints/average.pt
        if t.average_last > 0:
            self.average = WeightAverage(self.model, self.total_steps, t.average_last)
        if self.resume_state is not None:
            self._load_state(self.resume_state)
        self.net = self.model
        if self.dist.world > 1:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.net = DistributedDataParallel(self.model, device_ids=ids)
        self.diameter_m = {k: v["diameter"] * 1e-3 for k, v in read_models_info(self.data_root).items()}
        self.writer = None

    # ------------------------------------------------------------------------------------ state

    def state_dict(self) -> dict:
        return {
            "config": to_dict(self.cfg),
            "model": self.model.state_dict(),
            "optimizer": self.opt.state_dict(),
            "scaler": self.scaler.state_dict() if self.scaler.is_enabled() else None,
            "step": self.step,
            "epoch": self.epoch,
            "epoch_step": self.epoch_step,
            "total_steps": self.total_steps,
            "best": self.best,
            "recent_losses": list(self.recent_losses),
            "validated_step": self.validated_step,
            "obj_ids": list(self.obj_ids),
            "rng": rng_state(),
            **(self.average.state_dict() if self.average is not None else {}),
        }

    def _load_state(self, s: dict) -> None:
        path = self.ckpt_dir / "last.pt"
        try:
            self.model.load_state_dict(s["model"])
            self.opt.load_state_dict(s["optimizer"])
        except (RuntimeError, ValueError, KeyError) as e:
            raise CheckpointError(f"{path}: state does not fit the model ({e})") from e
        if s.get("scaler") and self.scaler.is_enabled():
            self.scaler.load_state_dict(s["scaler"])
        self.step, self.epoch, self.epoch_step = int(s["step"]), int(s["epoch"]), int(s["epoch_step"])
        self.best = s.get("best")
        self.recent_losses = [float(x) for x in s.get("recent_losses", [])]
        self.validated_step = s.get("validated_step")
        if self.average is not None:
            self.average.load_state_dict(s)
        set_rng_state(s["rng"])

    def _init_from(self, path: Path) -> None:
        """Weights of another run's checkpoint (``train.init``): same model kind, architecture and
        objects; the SITE offset is this training set's (set before)."""
        ckpt = load_checkpoint(path)
        own = to_dict(self.cfg)["model"]
        theirs = {**own, **ckpt["config"].get("model", {})}
        free = ("pretrained_path", "pnp_input_grad")  # what does not change the weights' shapes
        diff = sorted(k for k in own if k not in free and own[k] != theirs[k])
        if diff:
            k = diff[0]
            raise CheckpointError(f"{path}: train.init has model.{k}={theirs[k]!r}, this run {own[k]!r}")
        if [int(o) for o in ckpt.get("obj_ids", [])] != self.obj_ids:
            got = ckpt.get("obj_ids")
            raise CheckpointError(f"{path}: train.init estimates obj_ids {got}, this run {self.obj_ids}")
        state = {k: v for k, v in ckpt["model"].items() if not k.endswith("site_mean")}
        try:
            self.model.load_state_dict(state, strict=False)
        except RuntimeError as e:
            raise CheckpointError(f"{path}: state does not fit the model ({e})") from e

    def save(self, name: str) -> None:
        if self.dist.main:
            save_checkpoint(self.ckpt_dir / name, self.state_dict())

    # ------------------------------------------------------------------------------------- loop

    def _loader(self, epoch: int, start_batch: int):
        cached = self.cached is not None
        return tdata.build_loader(
            self.cached if cached else self.train_set,
            batch_size=self.local_batch,
            shuffle=True,
            seed=self.cfg.train.seed,
            epoch=epoch,
            distributed=self.dist.world > 1,
            num_workers=0 if cached else self.cfg.train.workers,  # in memory: nothing to overlap
            start_batch=start_batch,
            drop_last=True,
            pin_memory=self.device.type == "cuda",
        )

    def _autocast(self):
        if self.amp_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast("cuda", dtype=self.amp_dtype)

    def train_step(self, batch: dict, grad_norms: bool = False) -> dict[str, float]:
        """One optimiser step on an assembled batch; returns the (rank-local) loss means and, with
        ``grad_norms``, ``grad_{pnp,dec}_{term}`` (``term_grad_norms``)."""
        m = self.cfg.model
        for g in self.opt.param_groups:
            g["lr"] = lr_at(self.step, self.total_steps, self.cfg.optim)
        self.net.train()
        with self._autocast(), _capture(self.model, grad_norms) as feats:
            out = self.net(batch, batch["coords2d"], batch["obj_index"], batch["extent_m"])
        terms = supervised_losses(out, batch, m.use_normals, self.cfg.loss.mask_loss)
        check_finite(terms, self.step + 1, batch)  # 1-based, as in metrics.jsonl
        loss, means = total_loss(terms, self.cfg.loss)
        norms = term_grad_norms(means, feats, self.cfg.loss) if grad_norms else {}
        self.opt.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        if self.cfg.optim.grad_clip > 0:
            self.scaler.unscale_(self.opt)
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.optim.grad_clip)
        self.scaler.step(self.opt)
        self.scaler.update()
        if self.average is not None:
            self.average.update(self.model, self.step)
        self.step += 1
        rec = {"loss": float(loss.detach()), **{k: float(v.detach()) for k, v in means.items()}}
        self.recent_losses = (self.recent_losses + [rec["loss"]])[-self.loss_window :]
        return {**rec, **norms}

    def fit(self) -> dict:
        """Train until total_steps (or stop_after); returns a summary {step, epoch, best, last (the last
        step's metrics), refit, average (the path of average.pt, or None)}."""
        t = self.cfg.train
        if self.dist.main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(self.run_dir / "config.json", to_json_bytes(to_dict(self.cfg)))
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(self.run_dir / "tb"))
        bar = None
        if self.dist.main and self.progress:
            from tqdm import tqdm

            bar = tqdm(
                total=self.total_steps, initial=self.step, desc="pretrain", unit="step", dynamic_ncols=True
            )
        if t.cache_draws and self.cached is None and self.step < self.total_steps and not self._stopped():
            self.cached = self._cache_inputs(t.cache_draws)
        last = {}
        window = _Window()
        try:
            while self.step < self.total_steps and not self._stopped():
                loader = self._loader(self.epoch, self.epoch_step)
                exhausted = True
                t_wait = time.perf_counter()
                for raw in loader:
                    t_got = time.perf_counter()
                    if self.cached is not None:
                        batch = CachedDraws.to_batch(raw, self.device)
                    else:
                        batch = assemble_inputs(raw, self.cfg.model.modality, self.device)
                    if self.device.type == "cuda":
                        torch.cuda.synchronize(self.device)
                    t_in = time.perf_counter()
                    logging = (self.step + 1) % t.log_every == 0 or self.step + 1 == self.total_steps
                    last = self.train_step(batch, grad_norms=logging)
                    self.epoch_step += 1
                    if self.device.type == "cuda":
                        torch.cuda.synchronize(self.device)
                    t_done = time.perf_counter()
                    window.add(
                        t_got - t_wait, t_in - t_got, t_done - t_in, self.local_batch * self.dist.world, last
                    )
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(loss=f"{last['loss']:.4f}")
                    if self.step % t.log_every == 0 or self.step == self.total_steps:
                        self._log(window.flush())
                    if t.val_every and self.step % t.val_every == 0:
                        self._validate_and_keep_best()
                    if self.step % t.ckpt_every == 0:
                        self.save("last.pt")
                    if self.epoch_step >= self.steps_per_epoch:
                        break  # all ranks stop at the same count, whatever the sampler's padding
                    if self.step >= self.total_steps or self._stopped():
                        exhausted = False
                        break
                    t_wait = time.perf_counter()
                if exhausted:  # next epoch from its first batch
                    self.epoch += 1
                    self.epoch_step = 0
                    if not t.val_every:
                        self._validate_and_keep_best()
        except KeyboardInterrupt:
            self.save("last.pt")
            raise
        finally:
            if bar is not None:
                bar.close()
        finished = self.step >= self.total_steps
        if self.validated_step is None or (finished and self.validated_step != self.step):
            # the schedule's last weights compete too (val_every need not divide its length), and a run
            # shorter than an epoch still gets a best.pt; validated_step is saved, so rerunning a
            # finished run does not pick anew
            self._validate_and_keep_best()
        self.save("last.pt")
        average = None
        if finished and self.average is not None and self.average.n > 0:
            average = self.ckpt_dir / AVERAGE
            if self.dist.main:
                save_checkpoint(average, self.average.applied_to(self.state_dict()))
        refit = None
        if t.head_refit_steps and finished and not self._stopped():
            refit = self._refit_head()
        if self.writer is not None:
            self.writer.close()
        if self.dist.main:
            plot_curves(self.run_dir)
        return {
            "step": self.step, "epoch": self.epoch, "best": self.best, "last": last, "refit": refit,
            "average": average,
        }  # fmt: skip

    def _cache_inputs(self, draws: int) -> CachedDraws:
        """``train.cache_draws``: the assembled inputs of ``draws`` epochs of the training split
        (``training.input_cache``), with a progress bar on the main rank."""
        from tqdm import tqdm

        total = draws * len(self.train_set)
        quiet = not (self.dist.main and self.progress)
        with tqdm(total=total, desc="input cache", unit="crop", dynamic_ncols=True, disable=quiet) as bar:
            return CachedDraws(self.train_set, self.cfg.model.modality, draws, on_batch=bar.update)

    def _stopped(self, extra_steps: int = 0) -> bool:
        return self.stop_after is not None and self.step + extra_steps >= self.stop_after

    # ------------------------------------------------------------------------------- head refit

    def _refit_head(self) -> dict | None:
        """``train.head_refit_steps``: a fresh masked Patch-PnP trained on best.pt's frozen maps
        (``training.head_refit``). Writes checkpoints/refit.pt (the refitted model, with its val score)
        and makes it best.pt when it scores higher (always without a val split; the schedule's choice
        is kept as schedule_best.pt, which a rerun with other refit settings refits). Resumable: the
        maps are cached in checkpoints/refit_maps.pt and the head's state in refit_last.pt; a
        ``stop_after`` counts its steps after the schedule's. Returns {"score", "best"} (its val score,
        whether best.pt is the refit), None on a non-main rank or when stopped before its end."""
        try:
            return self._refit_head_main() if self.dist.main else None
        finally:
            if self.dist.world > 1:  # the other ranks wait for rank 0's refit
                dist.barrier()

    def _refit_head_main(self) -> dict | None:
        t, m = self.cfg.train, self.cfg.model
        done, last = self.ckpt_dir / "refit.pt", self.ckpt_dir / "refit_last.pt"
        kept = self.ckpt_dir / "schedule_best.pt"  # the schedule's best.pt, kept when a refit replaces it
        best = load_checkpoint(self.ckpt_dir / "best.pt")
        if best.get("refit_from_step") is None:  # the schedule's own choice (a new one if it was extended)
            save_checkpoint(kept, best)
        else:
            best = load_checkpoint(kept)
        from_step = int(best["step"])
        settings = [from_step, t.head_refit_steps, t.head_refit_batch, t.head_refit_lr,
                    t.head_refit_draws, t.head_refit_box]  # fmt: skip
        refitted = load_checkpoint(done) if done.is_file() else None
        if refitted is not None and refitted.get("refit_settings") != settings:
            done.unlink()  # refitted on another best.pt (a longer schedule) or with other settings: again
            refitted = None
        if refitted is None:
            self.model.load_state_dict(best["model"])
            maps = self._refit_maps(from_step)
            x = head_inputs(maps, "pred_masked", m.use_normals)
            box = batch_box_features(maps) if t.head_refit_box else None
            nbox = 0 if box is None else box.shape[1]
            head = new_head(m, x.shape[1], self.model.pnp.site_mean.cpu(), t.seed, nbox)
            refit = HeadRefit(head, x, maps, self.cfg.loss, t.head_refit_steps, t.head_refit_batch,
                              t.head_refit_lr, t.seed, box)  # fmt: skip
            if last.is_file():
                saved = load_weights_only(last, "a head-refit state")
                if saved.get("settings") == settings:
                    refit.load_state_dict(saved)
            if not self._train_refit(refit, last, settings):
                return None
            self.model.pnp = head.to(self.device)
            # the saved config describes the refitted head
            m.pnp_masked, m.pnp_box = True, t.head_refit_box
            self.model.cfg = self.model.cfg.model_copy(update={"pnp_masked": True, "pnp_box": m.pnp_box})
            val = self.validate()
            if val is not None:
                self._log_val({f"refit_{k}": v for k, v in val.items()})
            state = self.state_dict() | {"optimizer": refit.opt.state_dict()}
            state["refit_score"] = None if val is None else [val["add_s_recall"], -val["add_s_mean_m"]]
            state["refit_from_step"], state["refit_settings"] = from_step, settings
            save_checkpoint(done, state)
            refitted = state
        score = refitted.get("refit_score")
        taken = score is None or self.best is None or list(score) > list(self.best)
        if taken:
            save_checkpoint(self.ckpt_dir / "best.pt", refitted)
        return {"score": score, "best": taken}

    def _train_refit(self, refit: HeadRefit, last: Path, settings: list) -> bool:
        """Run ``refit`` to its end (or ``stop_after``), saving its state to ``last``; True when done."""
        t = self.cfg.train
        from tqdm import tqdm

        bar = tqdm(total=refit.steps, initial=refit.step, desc="head refit", unit="step",
                   dynamic_ncols=True, disable=not self.progress)  # fmt: skip
        try:
            while refit.step < refit.steps and not self._stopped(refit.step):
                rec = refit.train_step()
                bar.update(1)
                bar.set_postfix(loss=f"{rec['loss']:.4f}")
                if refit.step % t.log_every == 0 or refit.step == refit.steps:
                    rec = {"step": self.step + refit.step, **{f"refit_{k}": v for k, v in rec.items()}}
                    write_metrics(self.run_dir, self.writer, rec)
                if refit.step % t.ckpt_every == 0:
                    save_checkpoint(last, refit.state_dict() | {"settings": settings})
        finally:
            bar.close()
            save_checkpoint(last, refit.state_dict() | {"settings": settings})
        return refit.step >= refit.steps

    def _refit_maps(self, from_step: int) -> dict:
        """The frozen model's maps of ``head_refit_draws`` DZI draws of every training crop (no colour
        augmentation), cached in checkpoints/refit_maps.pt (tagged with best.pt's step)."""
        t, m = self.cfg.train, self.cfg.model
        path = self.ckpt_dir / "refit_maps.pt"
        if path.is_file():
            maps = load_weights_only(path, "a head-refit map cache")
            tag = (int(maps.pop("from_step", -1)), int(maps.pop("draws", -1)))
            if tag == (from_step, t.head_refit_draws) and set(CACHE_FIELDS) <= set(maps):
                return maps
        ds = tdata.PoseDataset(
            self.data_root, t.train_split, train=True, seed=t.seed, augment=False, obj_ids=self.obj_ids,
            modality=m.modality, input_res=m.input_size, output_res=m.output_size, source=t.source,
            n_model_points=REFIT_MODEL_POINTS,
        )  # fmt: skip
        from tqdm import tqdm

        with tqdm(total=len(ds) * t.head_refit_draws, desc="head refit: maps", unit="crop",
                  disable=not self.progress) as bar:  # fmt: skip
            maps = cache_maps(self.model, ds, m.modality, t.head_refit_batch, range(t.head_refit_draws),
                              self.device, bar.update)  # fmt: skip
        tagged = maps | {"from_step": torch.tensor(from_step), "draws": torch.tensor(t.head_refit_draws)}
        atomic_write_with(path, lambda tmp: torch.save(tagged, tmp), suffix=".tmp")
        return maps

    def _log(self, rec: dict) -> None:
        if not rec:
            return
        if self.dist.world > 1:  # log the mean over ranks of the rank-local losses
            keys = sorted(k for k in rec if k.startswith("loss"))
            v = torch.tensor([rec[k] for k in keys], dtype=torch.float64, device=self.device)  # nccl: on GPU
            dist.all_reduce(v)
            rec.update({k: float(x) / self.dist.world for k, x in zip(keys, v.tolist(), strict=True)})
        if not self.dist.main:
            return
        rec = {"step": self.step, "epoch": self.epoch, "lr": self.opt.param_groups[0]["lr"], **rec}
        write_metrics(self.run_dir, self.writer, rec)

    # ------------------------------------------------------------------------------- validation

    @torch.no_grad()
    def validate(self) -> dict | None:
        """ADD(-S) recall (< 0.1 diameter) on the val split; None without one. Rank 0 only."""
        if self.val_set is None or len(self.val_set) == 0:
            return None
        loader = tdata.build_loader(
            self.val_set, self.local_batch, shuffle=False, seed=self.cfg.train.seed, epoch=0
        )
        self.model.eval()
        errs, rel = [], []
        for raw in loader:
            batch = assemble_inputs(raw, self.cfg.model.modality, self.device)
            with self._autocast():
                out = self.model(batch, batch["coords2d"], batch["obj_index"], batch["extent_m"])
            R, t_m = decode_pose(out, batch)
            e = pose_errors(R, t_m, batch)
            errs += e.tolist()
            rel += [err / self.diameter_m[int(o)] for err, o in zip(e, batch["obj_id"].tolist(), strict=True)]
        rel = np.asarray(rel)
        return {
            "add_s_recall": float(np.mean(rel < 0.1)) if rel.size else 0.0,
            "add_s_mean_m": float(np.mean(errs)),
        }

    def _validate_and_keep_best(self) -> None:
        self.validated_step = self.step
        if not self.dist.main:
            if self.dist.world > 1:
                dist.barrier()
            return
        val = self.validate()
        if val is not None:
            # recall first; the mean error breaks ties (early on every recall is 0)
            score = [val["add_s_recall"], -val["add_s_mean_m"]]
            self._log_val(val)
        else:  # the mean over the last loss_window steps: one batch's loss is mostly noise
            score = [-float(np.mean(self.recent_losses))] if self.recent_losses else None  # higher is better
        if score is not None and (self.best is None or score > list(self.best)):
            self.best = score
            save_checkpoint(self.ckpt_dir / "best.pt", self.state_dict())
        if self.dist.world > 1:
            dist.barrier()

    def _log_val(self, val: dict) -> None:
        with open(self.run_dir / "metrics.jsonl", "a") as f:
            f.write(
                json.dumps(
                    {"step": self.step, "epoch": self.epoch, **{f"val_{k}": v for k, v in val.items()}}
                )
                + "\n"
            )
        for k, v in val.items():
            self.writer.add_scalar(f"val/{k}", v, self.step)


@contextlib.contextmanager
def _capture(model: torch.nn.Module, enabled: bool):
    """Record the outputs of the Patch-PnP trunk (``pnp.trunk``: what rotation and SITE share) and of
    the decoder (what all geometry and, through Patch-PnP, pose terms share) during a forward pass."""
    feats: dict[str, torch.Tensor] = {}
    handles = []
    if enabled:
        for name, mod in (
            ("pnp", getattr(getattr(model, "pnp", None), "trunk", None)),
            ("dec", getattr(model, "decoder", None)),
        ):
            if mod is not None:
                handles.append(mod.register_forward_hook(lambda _m, _i, o, n=name: feats.__setitem__(n, o)))
    try:
        yield feats
    finally:
        for h in handles:
            h.remove()


def term_grad_norms(means: dict[str, torch.Tensor], feats: dict[str, torch.Tensor], cfg) -> dict[str, float]:
    """|d(w_k L_k) / d features| for every weighted term k and captured feature (``_capture``):
    how hard each term pulls on what it shares with the others (a term that does not reach a
    feature is left out). Keys ``grad_{feature}_{term}``."""
    out = {}
    names = list(feats)
    if not names:  # a student: nothing shared to measure on
        return out
    for k, v in means.items():
        w = getattr(cfg, f"w_{k}")
        if w == 0 or not v.requires_grad:
            continue
        grads = torch.autograd.grad(w * v, [feats[n] for n in names], retain_graph=True, allow_unused=True)
        for n, g in zip(names, grads, strict=True):
            if g is not None:
                out[f"grad_{n}_{k}"] = float(g.float().norm())
    return out


class _Window:
    """Accumulates timings and losses between two log lines."""

    def __init__(self):
        self.reset()

    def reset(self):
        self.n, self.samples, self.t_data, self.t_inputs, self.t_compute = 0, 0, 0.0, 0.0, 0.0
        self.sums: dict[str, float] = {}
        self.last: dict[str, float] = {}

    def add(self, t_data, t_inputs, t_compute, samples, losses):
        self.n += 1
        self.samples += samples
        self.t_data += t_data
        self.t_inputs += t_inputs
        self.t_compute += t_compute
        for k, v in losses.items():
            if k.startswith("grad_"):  # measured on the logged step only
                self.last[k] = v
            else:
                self.sums[k] = self.sums.get(k, 0.0) + v

    def flush(self) -> dict:
        if not self.n:
            return {}
        total = self.t_data + self.t_inputs + self.t_compute
        rec = {("loss" if k == "loss" else f"loss_{k}"): v / self.n for k, v in self.sums.items()}
        rec.update(self.last)
        rec.update(
            samples_per_s=self.samples / max(total, 1e-9),
            time_data=self.t_data / max(total, 1e-9),
            time_inputs=self.t_inputs / max(total, 1e-9),
            time_compute=self.t_compute / max(total, 1e-9),
        )
        self.reset()
        return rec
