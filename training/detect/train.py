"""Training loop of the 2D detector: presets, schedule, exact resume, checkpoints, logs.

Run folder (as ``polar6d pretrain``'s): ``config.json`` (resolved), ``metrics.jsonl`` (one line per
logged step; validation lines carry ``val_ap50`` and ``val_ap50_obj{ID}``), ``tb/`` (TensorBoard),
``checkpoints/last.pt`` and ``checkpoints/best.pt``. ``best.pt`` is the highest mean validation AP50
over the objects when the dataset has a ``val`` split, else the lowest training loss averaged over the
last ``LOSS_WINDOW`` steps.

Checkpoints load with ``torch.load(weights_only=True)`` (tensors and plain Python; format
``polar6d-detector-v1``). Resume is exact: the frame order is a pure function of (seed, epoch), each
frame's augmentation of (seed, epoch, index), the lr of the step, and the checkpoint holds the model,
optimiser and torch RNG states (Faster R-CNN samples its anchors and proposals from the global RNG)
plus the position in the epoch.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from datagen.layout import atomic_write_bytes, atomic_write_with, to_json_bytes

from ..checkpoint import CheckpointError, load_weights_only, resume_from, rng_state, set_rng_state
from ..data import DeterministicSampler
from ..runlog import plot_curves, write_metrics
from ..sensor_aug import camera_model
from .data import DetectionDataset, collate_frames
from .model import DetectorConfig, build_detector

__all__ = ["DetectTrainConfig", "PRESETS", "resolve", "DetectTrainer", "load_detector", "FORMAT"]

FORMAT = "polar6d-detector-v1"
LOSS_WINDOW = 50


@dataclass
class DetectTrainConfig:
    """One detector run (``config.json``); ``model`` is a ``DetectorConfig`` dict."""

    preset: str = "cpu"
    model: dict = field(default_factory=dict)
    pretrained: str | None = None
    """None: backbone from scratch; "auto": the installed ImageNet EfficientNet-Lite0 (polar6d[pretrained]);
    or a path to a Lite0 state_dict"""
    steps: int = 1000
    batch_size: int = 4
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    final_lr_ratio: float = 0.05
    grad_clip: float = 10.0
    seed: int = 0
    threads: int | None = None
    workers: int = 0
    log_every: int = 10
    val_every: int = 200
    ckpt_every: int = 50
    train_split: str = "train"
    val_split: str = "val"
    objects: list[int] | None = None
    source: str = "pol"
    augment: bool = True
    background: float = 0.0
    """share of training frames drawn on a procedural background (training/background.py)"""
    sensor: float = 0.0
    """share of training frames seen through ``sensor_camera`` (training/sensor_aug.py)"""
    sensor_camera: dict | None = None
    """the target camera as a ``polarimetry.sensor.CameraModel`` dict (e.g. the captures' dataset.json)"""

    def to_dict(self) -> dict:
        return asdict(self)


# 10 epochs of the 400 train frames (320 x 256) of scenes/teacher_cpu.yaml: 20 min on the 2-core VM
# (docs/detect.md). rgb+pol: DoLP and AoLP beside S0 bring the fork and knife over AP50 0.8
# (0.812 / 0.838 against 0.770 / 0.769 with rgb alone)
_CPU = {
    "steps": 1000,
    "batch_size": 4,
    "val_every": 250,
    "pretrained": "auto",
    "model": {"inputs": "rgb+pol"},
}

PRESETS: dict[str, dict] = {
    "cpu": _CPU,
    # the same from a random backbone
    "cpu-scratch": {**_CPU, "pretrained": None},
    # tests: a few steps on a tiny dataset
    "tiny": {
        "steps": 4,
        "batch_size": 2,
        "warmup_steps": 1,
        "val_every": 2,
        "ckpt_every": 1,
        "log_every": 1,
        "model": {
            "fpn_channels": 16,
            "box_hidden": 32,
            "min_size": 48,
            "max_size": 96,
            "anchor_sizes": [8, 16, 32, 64],
        },
    },
}


def resolve(preset: str, overrides: dict | None = None) -> DetectTrainConfig:
    """A preset plus overrides ({field: value}; ``model`` merges key by key)."""
    if preset not in PRESETS:
        raise ValueError(f"--preset: '{preset}' unknown, expected one of {sorted(PRESETS)}")
    d = {"preset": preset, **PRESETS[preset]}
    for k, v in (overrides or {}).items():
        if k == "model":
            d["model"] = {**d.get("model", {}), **v}
        else:
            d[k] = v
    return from_dict(d)


def from_dict(d: dict) -> DetectTrainConfig:
    names = {f.name for f in fields(DetectTrainConfig)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"detector config: unknown keys {unknown}")
    cfg = DetectTrainConfig(**d)
    DetectorConfig.from_dict(cfg.model)  # checks the model keys
    for k in ("steps", "batch_size", "log_every", "ckpt_every"):
        if getattr(cfg, k) < 1:
            raise ValueError(f"{k}: must be >= 1, got {getattr(cfg, k)}")
    if not 0.0 <= cfg.background <= 1.0:
        raise ValueError(f"background: a share of frames in [0, 1], got {cfg.background}")
    if not 0.0 <= cfg.sensor <= 1.0:
        raise ValueError(f"sensor: a share of frames in [0, 1], got {cfg.sensor}")
    if cfg.sensor > 0:
        if cfg.sensor_camera is None:
            raise ValueError("sensor: a share > 0 needs a sensor camera (--sensor-camera)")
        if cfg.source != "pol":
            raise ValueError(f"sensor: simulates a camera on clean pol/ frames, not on source '{cfg.source}'")
    if cfg.sensor_camera is not None:
        from polarimetry.sensor import CameraModel

        try:
            CameraModel.from_dict(cfg.sensor_camera)
        except (TypeError, ValueError, KeyError) as e:
            raise ValueError(f"sensor_camera: {e}") from e
    return cfg


def lr_at(step: int, cfg: DetectTrainConfig) -> float:
    """Linear warm-up from 1 % over ``warmup_steps`` (at most a fifth of the run), then cosine."""
    warm = min(cfg.warmup_steps, cfg.steps // 5)
    if step < warm:
        return cfg.lr * (0.01 + 0.99 * step / warm)
    p = min(1.0, (step - warm) / max(1, cfg.steps - warm))
    return cfg.lr * (cfg.final_lr_ratio + (1 - cfg.final_lr_ratio) * 0.5 * (1 + math.cos(math.pi * p)))


def save_detector(path: Path, state: dict) -> None:
    state = {"format": FORMAT, **state}
    atomic_write_with(path, lambda tmp: torch.save(state, tmp), suffix=".tmp")


def load_detector_state(path: str | Path) -> dict:
    """A detector checkpoint (weights-only); anything else is a one-line CheckpointError naming the file."""
    path = Path(path)
    state = load_weights_only(path, "a polar6d detector checkpoint")
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        got = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(
            f"not a polar6d detector checkpoint (format {got!r}, expected {FORMAT!r})", str(path)
        )
    for key in ("config", "model", "obj_ids", "step"):
        if key not in state:
            raise CheckpointError(f"detector checkpoint lacks '{key}'", str(path))
    return state


def load_detector(path: str | Path, device: str | torch.device = "cpu"):
    """(model in eval mode, DetectTrainConfig, checkpoint dict)."""
    state = load_detector_state(path)
    try:
        cfg = from_dict(state["config"])
        model = build_detector(DetectorConfig.from_dict(cfg.model))
        model.load_state_dict(state["model"])
    except (ValueError, TypeError, RuntimeError) as e:
        raise CheckpointError(f"detector checkpoint does not rebuild ({e})", str(path)) from None
    return model.to(device).eval(), cfg, state


def predict_frames(model, dataset: DetectionDataset, device, batch_size: int = 4, progress=None) -> dict:
    """Detections of every frame: {(scene_id, im_id): [dict(obj_id, bbox (x, y, w, h), score)]}."""
    from .data import xyxy_to_xywh

    model.eval()
    out = {}
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=collate_frames)
    with torch.no_grad():
        for items in loader:
            res = model([it["image"].to(device) for it in items])
            for it, r in zip(items, res, strict=True):
                xywh = xyxy_to_xywh(r["boxes"].double().cpu().numpy())
                out[(it["scene_id"], it["im_id"])] = [
                    {
                        "obj_id": dataset.obj_ids[int(lab) - 1],
                        "bbox": [float(v) for v in b],
                        "score": float(s),
                    }
                    for b, lab, s in zip(xywh, r["labels"].tolist(), r["scores"].tolist(), strict=True)
                    if b[2] > 0 and b[3] > 0
                ]
            if progress is not None:
                progress.update(len(items))
    return out


class DetectTrainer:
    """Train a detector on ``data_root`` into ``run_dir`` (module docstring).

    ``stop_after``: stop (with a checkpoint) after this many steps in total, schedule unchanged (tests).
    """

    def __init__(
        self,
        cfg: DetectTrainConfig,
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
        state = resume_from(self.run_dir, resume, load=load_detector_state)
        if state is not None:
            cfg = from_dict(state["config"])
        self.cfg = cfg
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        self.device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        mcfg = DetectorConfig.from_dict(cfg.model)
        kw = dict(obj_ids=cfg.objects, inputs=mcfg.inputs, source=cfg.source)
        self.train_set = DetectionDataset(
            self.data_root,
            cfg.train_split,
            train=cfg.augment,
            seed=cfg.seed,
            p_background=cfg.background,
            p_sensor=cfg.sensor,
            sensor_camera=camera_model(cfg.sensor_camera),
            **kw,
        )
        self.obj_ids = list(self.train_set.obj_ids)
        if state is not None and [int(o) for o in state["obj_ids"]] != self.obj_ids:
            raise CheckpointError(
                f"{last}: checkpoint objects {state['obj_ids']} vs the dataset's {self.obj_ids}"
            )
        mcfg.num_classes = len(self.obj_ids)
        self.cfg.model = mcfg.to_dict()
        self.val_set = None
        if cfg.val_split and (self.data_root / cfg.val_split).is_dir():
            self.val_set = DetectionDataset(self.data_root, cfg.val_split, **{**kw, "obj_ids": self.obj_ids})
        self.steps_per_epoch = len(self.train_set) // cfg.batch_size
        if self.steps_per_epoch < 1:
            raise ValueError(
                f"--batch-size: {cfg.batch_size} exceeds the {len(self.train_set)} frames of "
                f"{self.data_root / cfg.train_split}"
            )
        pretrained = None if state is not None else cfg.pretrained  # on resume the weights are in last.pt
        self.model = build_detector(mcfg, pretrained=pretrained, seed=cfg.seed).to(self.device)
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.step, self.epoch, self.epoch_step, self.best = 0, 0, 0, None
        self.recent_losses: list[float] = []
        self.validated = False
        torch.manual_seed(cfg.seed)
        if state is not None:
            try:
                self.model.load_state_dict(state["model"])
                self.opt.load_state_dict(state["optimizer"])
            except (RuntimeError, ValueError, KeyError) as e:
                raise CheckpointError(f"{last}: state does not fit the model ({e})") from None
            self.step, self.epoch, self.epoch_step = (
                int(state["step"]),
                int(state["epoch"]),
                int(state["epoch_step"]),
            )
            self.best = state.get("best")
            self.recent_losses = [float(x) for x in state.get("recent_losses", [])]
            set_rng_state(state["rng"])
        self.writer = None

    def state_dict(self) -> dict:
        return {
            "config": self.cfg.to_dict(),
            "model": self.model.state_dict(),
            "optimizer": self.opt.state_dict(),
            "step": self.step,
            "epoch": self.epoch,
            "epoch_step": self.epoch_step,
            "best": self.best,
            "recent_losses": list(self.recent_losses),
            "obj_ids": list(self.obj_ids),
            "rng": rng_state(),
        }

    def _loader(self) -> DataLoader:
        self.train_set.set_epoch(self.epoch)
        sampler = DeterministicSampler(
            len(self.train_set),
            True,
            self.cfg.seed,
            self.epoch,
            drop_last=True,
            start=self.epoch_step * self.cfg.batch_size,
        )
        return DataLoader(
            self.train_set,
            batch_size=self.cfg.batch_size,
            sampler=sampler,
            collate_fn=collate_frames,
            num_workers=self.cfg.workers,
            drop_last=True,
        )

    def train_step(self, items: list[dict]) -> dict[str, float]:
        """One optimiser step on a list of frames; returns the loss terms."""
        for g in self.opt.param_groups:
            g["lr"] = lr_at(self.step, self.cfg)
        self.model.train()
        images = [it["image"].to(self.device) for it in items]
        targets = [
            {"boxes": it["boxes"].to(self.device), "labels": it["labels"].to(self.device)} for it in items
        ]
        terms = self.model(images, targets)
        loss = sum(terms.values())
        if not torch.isfinite(loss):
            raise ValueError(
                f"step {self.step + 1}: non-finite detector loss "
                f"({ {k: round(float(v), 4) for k, v in terms.items()} })"
            )
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        self.opt.step()
        self.step += 1
        rec = {"loss": float(loss.detach()), **{k: float(v.detach()) for k, v in terms.items()}}
        self.recent_losses = (self.recent_losses + [rec["loss"]])[-LOSS_WINDOW:]
        return rec

    def validate(self) -> dict | None:
        """AP50 per object on the val split (``training.detect.ap``); None without one."""
        from .ap import ap_per_object, gt_for_ap

        if self.val_set is None or len(self.val_set) == 0:
            return None
        dets = predict_frames(self.model, self.val_set, self.device, self.cfg.batch_size)
        ap = ap_per_object(dets, gt_for_ap(self.val_set.reader, self.val_set.split), self.obj_ids)
        vals = [v for v in ap.values() if not math.isnan(v)]
        rec = {"val_ap50": float(np.mean(vals)) if vals else 0.0}
        rec.update({f"val_ap50_obj{k}": (None if math.isnan(v) else v) for k, v in ap.items()})
        return rec

    def _validate_and_keep_best(self) -> None:
        self.validated = True
        val = self.validate()
        if val is not None:
            score = val["val_ap50"]
            self._write({"step": self.step, "epoch": self.epoch, **val})
        elif self.recent_losses:
            score = -float(np.mean(self.recent_losses))
        else:
            return
        if self.best is None or score > self.best:
            self.best = score
            save_detector(self.ckpt_dir / "best.pt", self.state_dict())

    def _write(self, rec: dict) -> None:
        write_metrics(self.run_dir, self.writer, rec)

    def fit(self) -> dict:
        """Train to ``steps`` (or ``stop_after``); returns {step, epoch, best, last}."""
        from torch.utils.tensorboard import SummaryWriter

        cfg = self.cfg
        self.run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(self.run_dir / "config.json", to_json_bytes(cfg.to_dict()))
        self.writer = SummaryWriter(str(self.run_dir / "tb"))
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(
                total=cfg.steps, initial=self.step, desc="detect train", unit="step", dynamic_ncols=True
            )
        last, sums, n, t0 = {}, {}, 0, time.perf_counter()
        try:
            while self.step < cfg.steps and not self._stopped():
                exhausted = True
                for items in self._loader():
                    last = self.train_step(items)
                    self.epoch_step += 1
                    n += 1
                    for k, v in last.items():
                        sums[k] = sums.get(k, 0.0) + v
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(loss=f"{last['loss']:.3f}")
                    if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                        dt = time.perf_counter() - t0
                        rec = {
                            k if k == "loss" else (k if k.startswith("loss_") else f"loss_{k}"): v / n
                            for k, v in sums.items()
                        }
                        rec.update(
                            step=self.step,
                            epoch=self.epoch,
                            lr=self.opt.param_groups[0]["lr"],
                            frames_per_s=n * cfg.batch_size / max(dt, 1e-9),
                        )
                        self._write(rec)
                        sums, n, t0 = {}, 0, time.perf_counter()
                    if cfg.val_every and self.step % cfg.val_every == 0:
                        self._validate_and_keep_best()
                    if self.step % cfg.ckpt_every == 0:
                        save_detector(self.ckpt_dir / "last.pt", self.state_dict())
                    if self.epoch_step >= self.steps_per_epoch:
                        break
                    if self.step >= cfg.steps or self._stopped():
                        exhausted = False
                        break
                if exhausted:
                    self.epoch += 1
                    self.epoch_step = 0
        except KeyboardInterrupt:
            save_detector(self.ckpt_dir / "last.pt", self.state_dict())
            raise
        finally:
            if bar is not None:
                bar.close()
        save_detector(self.ckpt_dir / "last.pt", self.state_dict())
        validated_now = self.validated and cfg.val_every and self.step % cfg.val_every == 0
        if self.step >= cfg.steps and not validated_now:  # the final weights are always scored
            self._validate_and_keep_best()
        if not (self.ckpt_dir / "best.pt").is_file():
            save_detector(self.ckpt_dir / "best.pt", self.state_dict())
        self.writer.close()
        plot_curves(self.run_dir)
        return {"step": self.step, "epoch": self.epoch, "best": self.best, "last": last}

    def _stopped(self) -> bool:
        return self.stop_after is not None and self.step >= self.stop_after
