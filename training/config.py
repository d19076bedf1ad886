"""Teacher (PPP-Net) training configuration: dataclasses, a preset registry and CLI help from docstrings.

A field's docstring (the string literal right after it) is its help text: ``field_help(ModelConfig)``
reads them from the source, so the CLI and the code never disagree. ``resolve(preset, **overrides)``
gives a validated ``PretrainConfig``; ``to_dict`` / ``from_dict`` round-trip it through plain JSON
types (written as ``RUN/config.json`` and stored inside every checkpoint).
"""

from __future__ import annotations

import ast
import copy
import dataclasses
import inspect
import textwrap
from dataclasses import dataclass, field
from typing import Any

MODALITIES = ("rgb", "polrgb", "polrgb+phyn")
BACKBONES = ("resnet18", "resnet34", "efficientnet_lite0")
MASK_LOSSES = ("bce", "l1")


class ConfigError(ValueError):
    """A bad configuration value; the message names the key path (``model.modality``)."""


@dataclass
class ModelConfig:
    backbone: str = "resnet34"
    """encoder: resnet18 | resnet34 (torchvision, weights=None) | efficientnet_lite0 (no SE, ReLU6)."""
    stages: int = 4
    """how many encoder stages (strides 4..32; ResNet layer1..layerN) each keeps; fewer = smaller, faster."""
    pretrained_path: str | None = None
    """optional local state_dict (.pth) of the backbone to initialise the encoders from; auto
    (efficientnet_lite0 only) = the ImageNet weights of the extra polar6d[pretrained]; no download."""
    input_size: int = 256
    """side of the square input crop in pixels (must be divisible by 2**(stages+1))."""
    output_size: int = 64
    """side of the geometry outputs (mask, NOCS, normals); always input_size / 4."""
    modality: str = "polrgb+phyn"
    """input modality: rgb (S0 only) | polrgb (4 polariser images + AoLP/DoLP) | polrgb+phyn (+ priors)."""
    use_normals: bool = True
    """predict surface normals (head, loss and Patch-PnP input); off for Table 1's NOCS-only rows."""
    num_classes: int = 1
    """number of object classes; heads have per-class output channels selected by obj_index."""
    stem_channels: int = 16
    """channels of the shared per-angle / per-prior 3x3 fusion convs."""
    fused_channels: int = 32
    """channels the fused polarimetric (or prior) input gives each encoder."""
    decoder_channels: int = 128
    """channels of each decoder block (one per skip level)."""
    norm: str = "batch"
    """normalisation in encoders/decoder: batch (BatchNorm; SyncBatchNorm under GPU DDP) | group."""
    pnp_channels: int = 128
    """channels of the Patch-PnP conv stack."""
    pnp_fc: tuple[int, int] = (1024, 256)
    """hidden sizes of the Patch-PnP fully connected layers."""


@dataclass
class LossConfig:
    w_rot: float = 1.0
    """weight of L_R (symmetry-aware point matching, rotation only)."""
    w_center: float = 1.0
    """weight of L_center (SITE dx, dy)."""
    w_z: float = 1.0
    """weight of L_z (SITE z-ratio)."""
    w_mask: float = 1.0
    """weight of L_mask (on the visible mask; its form is mask_loss)."""
    mask_loss: str = "bce"
    """L_mask form: bce (binary cross-entropy on the logits) | l1 (PPP-Net's L1 on sigmoid probabilities)."""
    w_xyz: float = 1.0
    """weight of L_xyz (masked L1 on NOCS)."""
    w_normal: float = 1.0
    """weight of L_normal (1 - cos on GT-mask pixels)."""


@dataclass
class OptimConfig:
    lr: float = 2e-4
    """peak learning rate of Adam."""
    weight_decay: float = 0.0
    """Adam weight decay."""
    schedule: str = "cosine"
    """lr schedule: cosine (warm-up, cosine to lr*final_lr_ratio) | step (warm-up, x gamma at milestones)."""
    warmup_steps: int = 100
    """linear warm-up steps (from lr * 0.01)."""
    final_lr_ratio: float = 0.0
    """cosine: final lr as a fraction of the peak lr."""
    milestones: tuple[float, ...] = (0.25, 0.5, 0.75)
    """step: fractions of the total steps at which the lr is multiplied by gamma."""
    gamma: float = 0.5
    """step: lr factor at each milestone."""
    grad_clip: float = 0.0
    """clip the global gradient norm to this value (0 = off)."""


@dataclass
class TrainConfig:
    batch_size: int = 8
    """global batch size (split evenly across DDP ranks)."""
    epochs: int = 200
    """passes over the training split (the schedule spans epochs * steps_per_epoch unless max_steps)."""
    max_steps: int | None = None
    """stop after this many optimiser steps (overrides epochs for the schedule length)."""
    workers: int = 2
    """DataLoader worker processes per rank."""
    device: str = "auto"
    """cpu | cuda | auto (cuda when available)."""
    amp: bool = True
    """mixed precision on GPU (bf16 when supported, else fp16 with a grad scaler); never on CPU."""
    seed: int = 0
    """seed of model init, data order and augmentation."""
    log_every: int = 10
    """write metrics.jsonl / TensorBoard every N steps."""
    ckpt_every: int = 500
    """write checkpoints/last.pt every N steps (and at the end or on interrupt)."""
    val_every: int = 0
    """validate (ADD(-S) recall on the val split) every N steps; 0 = once per epoch."""
    train_split: str = "train"
    """dataset split to train on."""
    val_split: str = "val"
    """validation split (skipped when absent; best.pt then tracks the training loss)."""
    threads: int = 0
    """torch CPU threads (0 = leave torch's default)."""
    augment: bool = True
    """colour + DZI augmentation on the training split."""
    objects: tuple[int, ...] | None = None
    """obj_ids to train on (null = every object of the dataset's models_info); one class per object."""


@dataclass
class PretrainConfig:
    preset: str = "paper"
    """name of the preset this config started from."""
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def validate(self) -> PretrainConfig:
        m, o, t = self.model, self.optim, self.train
        _check(m.modality in MODALITIES, "model.modality", f"must be one of {MODALITIES}, got {m.modality!r}")
        _check(m.backbone in BACKBONES, "model.backbone", f"must be one of {BACKBONES}, got {m.backbone!r}")
        _check(1 <= m.stages <= 4, "model.stages", f"must be 1..4, got {m.stages}")
        _check(m.norm in ("batch", "group"), "model.norm", f"must be batch or group, got {m.norm!r}")
        _check(
            m.pretrained_path != "auto" or m.backbone == "efficientnet_lite0",
            "model.pretrained_path",
            f"auto needs model.backbone=efficientnet_lite0 (got {m.backbone}); give a file for a ResNet",
        )
        div = 2 ** (m.stages + 1)
        _check(
            m.input_size >= 8 and m.input_size % div == 0,
            "model.input_size",
            f"must be >= 8 and divisible by {div} (2**(stages+1)), got {m.input_size}",
        )
        _check(
            m.output_size * 4 == m.input_size,
            "model.output_size",
            f"must be input_size / 4 = {m.input_size // 4}, got {m.output_size}",
        )
        _check(m.num_classes >= 1, "model.num_classes", "must be >= 1")
        for k in ("stem_channels", "fused_channels", "decoder_channels", "pnp_channels"):
            v = getattr(m, k)
            _check(v >= 1, f"model.{k}", "must be >= 1")
            if m.norm == "group" or k == "pnp_channels":
                _check(v % _groups(v) == 0, f"model.{k}", "must be divisible by its GroupNorm group count")
        _check(len(m.pnp_fc) == 2 and min(m.pnp_fc) >= 1, "model.pnp_fc", "must be two positive ints")
        _check(o.lr > 0, "optim.lr", "must be > 0")
        _check(o.schedule in ("cosine", "step"), "optim.schedule", "must be cosine or step")
        _check(o.warmup_steps >= 0, "optim.warmup_steps", "must be >= 0")
        _check(all(0 < x < 1 for x in o.milestones), "optim.milestones", "must be fractions in (0, 1)")
        _check(t.batch_size >= 1, "train.batch_size", "must be >= 1")
        _check(t.epochs >= 1, "train.epochs", "must be >= 1")
        _check(t.max_steps is None or t.max_steps >= 1, "train.max_steps", "must be >= 1")
        _check(t.workers >= 0, "train.workers", "must be >= 0")
        _check(t.device in ("cpu", "cuda", "auto"), "train.device", "must be cpu, cuda or auto")
        _check(
            t.objects is None
            or isinstance(t.objects, list | tuple)
            and len(t.objects) > 0
            and all(isinstance(o, int) and not isinstance(o, bool) for o in t.objects),
            "train.objects",
            f"must be null or a non-empty list of obj_ids, got {t.objects!r}",
        )
        if t.objects is not None:
            t.objects = tuple(sorted(set(t.objects)))
        for k, v in dataclasses.asdict(self.loss).items():
            if k.startswith("w_"):
                _check(v >= 0, f"loss.{k}", "must be >= 0")
        _check(
            self.loss.mask_loss in MASK_LOSSES,
            "loss.mask_loss",
            f"must be one of {MASK_LOSSES}, got {self.loss.mask_loss!r}",
        )
        return self


def _groups(c: int) -> int:
    """GroupNorm group count used for a layer of c channels (32, or fewer for thin layers)."""
    for g in (32, 16, 8, 4, 2, 1):
        if c % g == 0 and c // g >= 2 or g == 1:
            return g
    return 1


def _check(ok: bool, key: str, msg: str) -> None:
    if not ok:
        raise ConfigError(f"{key}: {msg}")


# --------------------------------------------------------------------------------------------- presets


def _cpu_small() -> PretrainConfig:
    return PretrainConfig(
        preset="cpu-small",
        model=ModelConfig(
            backbone="resnet18",
            stages=3,
            input_size=64,
            output_size=16,
            stem_channels=8,
            fused_channels=16,
            decoder_channels=64,
            norm="group",
            pnp_channels=64,
            pnp_fc=(256, 128),
        ),
        # a small net from scratch and few steps: Adam 1e-3 (PPP-Net's 2e-4 is for ImageNet-initialised
        # ResNet-34s over 200 epochs); at 1e-3, 16 fixed crops overfit in 200 steps
        optim=OptimConfig(lr=1e-3, schedule="cosine", warmup_steps=50),
        # 1500 steps x 8 crops: ~20-40 min at the 5-11 samples/s measured on 1 CPU core
        train=TrainConfig(batch_size=8, epochs=20, max_steps=1500, workers=1, log_every=10, ckpt_every=200),
    )


def _cpu_roi96() -> PretrainConfig:
    # cpu-small at a 96 px ROI (24 x 24 outputs): a thin object (fork, knife) covers ~11 output pixels
    # of cpu-small's 16 x 16 and 2.25x as many here; ~2.25x the network cost per crop
    cfg = _cpu_small()
    cfg.preset = "cpu-roi96"
    cfg.model.input_size, cfg.model.output_size = 96, 24
    return cfg


def _paper() -> PretrainConfig:
    # PPP-Net: ResNet-34 x2, 256 -> 64, batch 8, Adam 2e-4, 200 epochs, lr x0.5 at 50/100/150 epochs.
    return PretrainConfig(
        preset="paper",
        model=ModelConfig(),
        optim=OptimConfig(
            lr=2e-4, schedule="step", warmup_steps=1000, milestones=(0.25, 0.5, 0.75), gamma=0.5
        ),
        train=TrainConfig(batch_size=8, epochs=200, workers=4),
    )


def _tiny() -> PretrainConfig:
    # Test-sized: 32 -> 8, two ResNet-18 stages, thin layers.
    return PretrainConfig(
        preset="tiny",
        model=ModelConfig(
            backbone="resnet18",
            stages=2,
            input_size=32,
            output_size=8,
            stem_channels=4,
            fused_channels=8,
            decoder_channels=16,
            norm="group",
            pnp_channels=16,
            pnp_fc=(32, 32),
        ),
        optim=OptimConfig(lr=1e-3, schedule="cosine", warmup_steps=0),
        train=TrainConfig(batch_size=4, epochs=1, workers=0, log_every=1, ckpt_every=1000, val_every=0),
    )


PRESETS = {"cpu-small": _cpu_small, "cpu-roi96": _cpu_roi96, "paper": _paper, "tiny": _tiny}


def resolve(preset: str, overrides: dict[str, Any] | None = None) -> PretrainConfig:
    """Preset + dotted overrides (``{"model.modality": "rgb"}``) -> validated config."""
    if preset not in PRESETS:
        raise ConfigError(f"preset: unknown {preset!r}, choose from {sorted(PRESETS)}")
    cfg = PRESETS[preset]()
    for key, value in (overrides or {}).items():
        section, _, name = key.partition(".")
        sub = getattr(cfg, section, None)
        if (
            sub is None
            or not dataclasses.is_dataclass(sub)
            or name not in {f.name for f in dataclasses.fields(sub)}
        ):
            raise ConfigError(f"{key}: unknown config key")
        cur = getattr(sub, name)
        if cur is not None and value is not None and not _same_kind(cur, value):
            raise ConfigError(f"{key}: expected {type(cur).__name__}, got {value!r}")
        setattr(sub, name, tuple(value) if isinstance(cur, tuple) else value)
    return cfg.validate()


def _same_kind(cur: Any, value: Any) -> bool:
    if isinstance(cur, bool) or isinstance(value, bool):
        return isinstance(cur, bool) and isinstance(value, bool)
    if isinstance(cur, float):
        return isinstance(value, int | float)
    if isinstance(cur, tuple):
        return isinstance(value, list | tuple)
    return isinstance(value, type(cur))


def to_dict(cfg: PretrainConfig) -> dict:
    """Plain JSON types only (tuples become lists) so it fits checkpoints loaded with weights_only=True."""

    def plain(x):
        if isinstance(x, dict):
            return {k: plain(v) for k, v in x.items()}
        if isinstance(x, list | tuple):
            return [plain(v) for v in x]
        return x

    return plain(dataclasses.asdict(cfg))


def from_dict(d: dict) -> PretrainConfig:
    """Inverse of ``to_dict``; unknown keys raise ConfigError naming them."""
    d = copy.deepcopy(d)
    kw = {}
    sections = {"model": ModelConfig, "loss": LossConfig, "optim": OptimConfig, "train": TrainConfig}
    for k, v in d.items():
        if k == "preset":
            kw[k] = v
        elif k in sections:
            cls = sections[k]
            names = {f.name: f for f in dataclasses.fields(cls)}
            bad = set(v) - set(names)
            if bad:
                raise ConfigError(f"{k}.{sorted(bad)[0]}: unknown config key")
            vals = {n: (tuple(x) if isinstance(x, list) else x) for n, x in v.items()}
            kw[k] = cls(**vals)
        else:
            raise ConfigError(f"{k}: unknown config key")
    return PretrainConfig(**kw).validate()


def field_help(cls: type) -> dict[str, str]:
    """{field name: docstring} read from the class source (the string literal after each field)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    out = {}
    for a, b in zip(body, body[1:], strict=False):
        if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name):
            if (
                isinstance(b, ast.Expr)
                and isinstance(b.value, ast.Constant)
                and isinstance(b.value.value, str)
            ):
                out[a.target.id] = " ".join(b.value.value.split())
    return out
