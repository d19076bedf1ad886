"""Teacher (PPP-Net) training configuration: a pydantic schema, a preset registry and the CLI's help.

A field's ``description`` is its help text (``field_help(ModelConfig)``), so the CLI and the code never
disagree. ``resolve(preset, overrides)`` gives a validated ``PretrainConfig``; ``to_dict`` /
``from_dict`` round-trip it through plain JSON types (written as ``RUN/config.json`` and stored inside
every checkpoint). Validation is strict (``"3"`` is not an int) and runs on construction and on every
assignment; a failure is a ``ConfigError`` naming the key path (``model.stages: must be <= 4, got 7``).
"""

from __future__ import annotations

from typing import Annotated, Any, ClassVar, Literal, get_args

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    model_validator,
)

from polar6d.errors import Polar6dError

Modality = Literal["rgb", "polrgb", "polrgb+phyn"]
Backbone = Literal["resnet18", "resnet34", "efficientnet_lite0"]
MaskLoss = Literal["bce", "l1"]
Device = Literal["cpu", "cuda", "auto"]
MODALITIES: tuple[str, ...] = get_args(Modality)
BACKBONES: tuple[str, ...] = get_args(Backbone)
MASK_LOSSES: tuple[str, ...] = get_args(MaskLoss)
DEVICES: tuple[str, ...] = get_args(Device)


class ConfigError(Polar6dError):
    """A bad configuration value; ``key_path`` names it (``model.modality``)."""


class _Invalid(ValueError):
    """A cross-field check's failure: ``field`` (of the section being validated) and ``reason``."""

    def __init__(self, field: str, reason: str):
        super().__init__(reason)
        self.field, self.reason = field, reason


def _tuple(v: Any) -> Any:
    # JSON (config.json, checkpoints, --set) has lists where the config keeps tuples
    return tuple(v) if isinstance(v, list) else v


Positive = Annotated[int, Field(ge=1)]
Fraction = Annotated[float, Field(gt=0, lt=1)]


class _Section(BaseModel):
    """Strict, closed, validated on assignment; any failure is a ConfigError with the key path."""

    model_config = ConfigDict(extra="forbid", strict=True, validate_assignment=True)
    SECTION: ClassVar[str] = ""  # key-path prefix of this class's errors

    def __init__(self, **data: Any):
        try:
            super().__init__(**data)
        except ValidationError as e:
            raise _config_error(e, type(self)) from None

    def __setattr__(self, name: str, value: Any):
        old = self.__dict__.get(name)
        try:
            super().__setattr__(name, value)
        except ValidationError as e:
            # pydantic keeps a value that only a cross-field check refused: put the old one back
            if name in type(self).model_fields:
                self.__dict__[name] = old
            raise _config_error(e, type(self)) from None


class ModelConfig(_Section):
    SECTION: ClassVar[str] = "model"

    kind: Literal["teacher", "student"] = Field(
        "teacher",
        description="teacher (PPP-Net: encoders, geometry decoder, Patch-PnP) | student (a direct pose "
        "regressor on the same inputs, for self-supervised fine-tuning).",
    )
    student_channels: Annotated[tuple[Positive, ...], BeforeValidator(_tuple)] = Field(
        (32, 64, 128),
        min_length=1,
        description="student only: widths of its encoder levels (each halves the resolution, after the "
        "input's 2x2 pooling).",
    )
    backbone: Backbone = Field(
        "resnet34",
        description="encoder: resnet18 | resnet34 (torchvision, weights=None) | efficientnet_lite0 "
        "(no SE, ReLU6).",
    )
    stages: int = Field(
        4,
        ge=1,
        le=4,
        description="how many encoder stages (strides 4..32; ResNet layer1..layerN) each keeps; fewer = "
        "smaller, faster.",
    )
    pretrained_path: str | None = Field(
        None,
        description="optional local state_dict (.pth) of the backbone to initialise the encoders from; "
        "auto (efficientnet_lite0 only) = the ImageNet weights of the extra polar6d[pretrained]; no "
        "download.",
    )
    input_size: int = Field(
        256, description="side of the square input crop in pixels (must be divisible by 2**(stages+1))."
    )
    output_size: int = Field(
        64, description="side of the geometry outputs (mask, NOCS, normals); always input_size / 4."
    )
    modality: Modality = Field(
        "polrgb+phyn",
        description="input modality: rgb (S0 only) | polrgb (4 polariser images + AoLP/DoLP) | "
        "polrgb+phyn (+ priors).",
    )
    use_normals: bool = Field(
        True,
        description="predict surface normals (head, loss and Patch-PnP input); off for Table 1's NOCS-only "
        "rows.",
    )
    num_classes: int = Field(
        1,
        ge=1,
        description="number of object classes; heads have per-class output channels selected by obj_index.",
    )
    stem_channels: int = Field(
        16, ge=1, description="channels of the shared per-angle / per-prior 3x3 fusion convs."
    )
    fused_channels: int = Field(
        32, ge=1, description="channels the fused polarimetric (or prior) input gives each encoder."
    )
    decoder_channels: int = Field(
        128, ge=1, description="channels of each decoder block (one per skip level)."
    )
    norm: Literal["batch", "group"] = Field(
        "batch",
        description="normalisation in encoders/decoder: batch (BatchNorm; SyncBatchNorm under GPU DDP) | "
        "group.",
    )
    pnp_channels: int = Field(128, ge=1, description="channels of the Patch-PnP conv stack.")
    pnp_fc: Annotated[tuple[Positive, Positive], BeforeValidator(_tuple)] = Field(
        (1024, 256), description="hidden sizes of the Patch-PnP fully connected layers."
    )
    pnp_masked: bool = Field(
        False,
        description="Patch-PnP reads the object maps multiplied by the predicted mask, the mask appended "
        "as a channel (their background is never supervised); a head refit (train.head_refit_steps) "
        "always sets it.",
    )
    pnp_box: bool = Field(
        False,
        description="the pose head's fully connected layers (Patch-PnP's; a student's) also read the "
        "input box in ROI units (x0, y0, "
        "x1, y1, ln w, ln h; roi_box_features): depth needs the object's extent to ~2 %, which a 16 x "
        "16 map gives to ~6 %; the head refit sets it with train.head_refit_box.",
    )
    pnp_input_grad: float = Field(
        1.0,
        ge=0.0,
        le=1.0,
        description="scale of the gradient the Patch-PnP's pose losses send back into the NOCS / normal "
        "maps it reads: 1 = end to end (GDR-Net); 0 = the maps learn from their own losses only.",
    )

    @model_validator(mode="after")
    def _consistent(self) -> ModelConfig:
        if self.pretrained_path == "auto" and self.backbone != "efficientnet_lite0":
            raise _Invalid(
                "pretrained_path",
                f"auto needs model.backbone=efficientnet_lite0 (got {self.backbone}); give a file for a "
                "ResNet",
            )
        div = 2 ** (self.stages + 1)
        if self.input_size < 8 or self.input_size % div:
            raise _Invalid(
                "input_size", f"must be >= 8 and divisible by {div} (2**(stages+1)), got {self.input_size}"
            )
        if self.kind == "student":
            div = 2 ** (1 + len(self.student_channels))
            if self.input_size % div:
                raise _Invalid(
                    "student_channels",
                    f"{len(self.student_channels)} levels need input_size divisible by {div}, got "
                    f"{self.input_size}",
                )
            if self.use_normals:
                raise _Invalid("use_normals", "a student has no normals head; set it to false")
            if self.pretrained_path:
                raise _Invalid("pretrained_path", "a student has no pretrained backbone; set it to null")
        if self.output_size * 4 != self.input_size:
            raise _Invalid(
                "output_size", f"must be input_size / 4 = {self.input_size // 4}, got {self.output_size}"
            )
        return self


class LossConfig(_Section):
    SECTION: ClassVar[str] = "loss"

    w_rot: float = Field(
        1.0, ge=0, description="weight of L_R (symmetry-aware point matching, rotation only)."
    )
    w_center: float = Field(1.0, ge=0, description="weight of L_center (SITE dx, dy).")
    w_z: float = Field(1.0, ge=0, description="weight of L_z (SITE z-ratio).")
    w_mask: float = Field(
        1.0, ge=0, description="weight of L_mask (on the visible mask; its form is mask_loss)."
    )
    mask_loss: MaskLoss = Field(
        "bce",
        description="L_mask form: bce (binary cross-entropy on the logits) | l1 (PPP-Net's L1 on sigmoid "
        "probabilities).",
    )
    w_xyz: float = Field(1.0, ge=0, description="weight of L_xyz (masked L1 on NOCS).")
    w_normal: float = Field(1.0, ge=0, description="weight of L_normal (1 - cos on GT-mask pixels).")


class OptimConfig(_Section):
    SECTION: ClassVar[str] = "optim"

    lr: float = Field(2e-4, gt=0, description="peak learning rate of Adam.")
    weight_decay: float = Field(0.0, description="Adam weight decay.")
    schedule: Literal["cosine", "step"] = Field(
        "cosine",
        description="lr schedule: cosine (warm-up, cosine to lr*final_lr_ratio) | step (warm-up, x gamma "
        "at milestones).",
    )
    warmup_steps: int = Field(100, ge=0, description="linear warm-up steps (from lr * 0.01).")
    final_lr_ratio: float = Field(0.0, description="cosine: final lr as a fraction of the peak lr.")
    milestones: Annotated[tuple[Fraction, ...], BeforeValidator(_tuple)] = Field(
        (0.25, 0.5, 0.75),
        description="step: fractions of the total steps at which the lr is multiplied by gamma.",
    )
    gamma: float = Field(0.5, description="step: lr factor at each milestone.")
    grad_clip: float = Field(0.0, description="clip the global gradient norm to this value (0 = off).")


def _obj_ids(v: Any) -> Any:
    # one class per object, in obj_id order, whatever order (or repeats) the user gave
    return tuple(sorted(set(v))) if isinstance(v, tuple) else v


class TrainConfig(_Section):
    SECTION: ClassVar[str] = "train"

    batch_size: int = Field(8, ge=1, description="global batch size (split evenly across DDP ranks).")
    epochs: int = Field(
        200,
        ge=1,
        description="passes over the training split (the schedule spans epochs * steps_per_epoch unless "
        "max_steps).",
    )
    max_steps: int | None = Field(
        None,
        ge=1,
        description="stop after this many optimiser steps (overrides epochs for the schedule length).",
    )
    workers: int = Field(2, ge=0, description="DataLoader worker processes per rank.")
    device: Device = Field("auto", description="cpu | cuda | auto (cuda when available).")
    amp: bool = Field(
        True,
        description="mixed precision on GPU (bf16 when supported, else fp16 with a grad scaler); never on "
        "CPU.",
    )
    seed: int = Field(0, description="seed of model init, data order and augmentation.")
    log_every: int = Field(10, ge=1, description="write metrics.jsonl / TensorBoard every N steps.")
    ckpt_every: int = Field(
        500, ge=1, description="write checkpoints/last.pt every N steps (and at the end or on interrupt)."
    )
    val_every: int = Field(
        0, ge=0, description="validate (ADD(-S) recall on the val split) every N steps; 0 = once per epoch."
    )
    train_split: str = Field("train", description="dataset split to train on.")
    val_split: str = Field(
        "val", description="validation split (skipped when absent; best.pt then tracks the training loss)."
    )
    threads: int = Field(0, description="torch CPU threads (0 = leave torch's default).")
    source: Literal["pol", "raw"] = Field(
        "pol",
        description="inputs: pol (the rendered / ingested Stokes) | raw (the raw/ sensor mosaics through "
        "the dataset's sensor camera).",
    )
    sensor: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="share of training draws whose frame is seen through train.sensor_camera first (its "
        "mosaic, lens blur, analyser contrast and noise, inverted as --source raw reads a capture); needs "
        "source pol.",
    )
    sensor_camera: dict | None = Field(
        None,
        description="the target camera for train.sensor, a polarimetry.sensor.CameraModel dict (pretrain "
        "--sensor-camera DIR copies the one in DIR/dataset.json, e.g. the captures').",
    )
    init: str | None = Field(
        None,
        description="start from this checkpoint's weights (same model; optimiser, step and schedule start "
        "afresh), e.g. a student trained further on other data.",
    )
    average_last: float = Field(
        0.0,
        ge=0,
        le=1,
        description="> 0: also write checkpoints/average.pt, the weights averaged uniformly over this final "
        "fraction of the steps (as finetune.average_last; it suits a constant lr, optim.final_lr_ratio=1: "
        "a cosine to 0 already ends on quiet steps); 0: none. best.pt is chosen as without it; the head "
        "refit does not touch average.pt.",
    )
    head_refit_steps: int = Field(
        0,
        ge=0,
        description="after the schedule, train a fresh masked Patch-PnP (model.pnp_masked) alone on the "
        "frozen best network's maps of the training crops for this many steps (0 = off); best.pt takes "
        "it when the val split scores it higher (always without a val split).",
    )
    head_refit_batch: int = Field(32, ge=1, description="crops per head-refit step.")
    head_refit_box: bool = Field(
        True, description="the refitted head reads the input box as well (model.pnp_box)."
    )
    head_refit_lr: float = Field(1e-3, gt=0, description="Adam lr of the head refit (cosine to 0).")
    head_refit_draws: int = Field(
        1, ge=1, description="DZI draws of each training crop cached for the head refit."
    )
    augment: bool = Field(True, description="colour + DZI augmentation on the training split.")
    cache_draws: int = Field(
        0,
        ge=0,
        description="assemble this many epochs' draws (DZI boxes and augmentation of epochs 0..N-1) of "
        "every training crop once, hold them in memory and train on them (epoch e reads draw e mod N; "
        "~0.25 MB per crop and draw at a 64 px ROI); 0 = read and assemble every batch.",
    )
    model_points: int = Field(
        3000,
        ge=3,
        description="model points per training crop of the point-matching rotation loss (its cost grows "
        "with points x symmetries).",
    )
    objects: Annotated[tuple[int, ...] | None, BeforeValidator(_tuple), AfterValidator(_obj_ids)] = Field(
        None,
        min_length=1,
        description="obj_ids to train on (null = every object of the dataset's models_info); one class "
        "per object.",
    )

    @model_validator(mode="after")
    def _sensor_needs_a_camera(self) -> TrainConfig:
        if self.sensor_camera is not None:
            from .sensor_aug import camera_model

            try:
                camera_model(self.sensor_camera)
            except (TypeError, ValueError, KeyError) as e:
                raise _Invalid("sensor_camera", f"not a sensor camera model ({e})") from None
        if self.sensor > 0:
            if self.sensor_camera is None:
                raise _Invalid(
                    "sensor", "a share > 0 needs train.sensor_camera (pretrain --sensor-camera DIR)"
                )
            if self.source != "pol":
                raise _Invalid(
                    "sensor", f"simulates a camera on clean pol/ frames, not on source '{self.source}'"
                )
        return self


class PretrainConfig(_Section):
    preset: str = Field("paper", description="name of the preset this config started from.")
    model: ModelConfig = Field(default_factory=ModelConfig)
    loss: LossConfig = Field(default_factory=LossConfig)
    optim: OptimConfig = Field(default_factory=OptimConfig)
    train: TrainConfig = Field(default_factory=TrainConfig)

    @model_validator(mode="after")
    def _refit_needs_a_teacher(self) -> PretrainConfig:
        if self.train.head_refit_steps and self.model.kind != "teacher":
            kind = self.model.kind
            raise _Invalid("train.head_refit_steps", f"a {kind} has no Patch-PnP to refit; set it to 0")
        return self


class FinetuneConfig(_Section):
    """S2P3 self-supervised fine-tuning (``polar6d finetune``; ``training.selfsup`` for the terms). A
    weight of 0 switches its term off (and skips what only it needs: no rendering without the mask,
    normal, physics and AoLP terms)."""

    SECTION: ClassVar[str] = "finetune"

    steps: int = Field(600, ge=1, description="optimiser steps of the fine-tuning run.")
    batch_size: int = Field(8, ge=1, description="crops per step.")
    lr: float = Field(
        3e-4,
        gt=0,
        description="Adam learning rate (peak, after a linear warm-up). On make selfsup-cpu, 3e-4 "
        "(3 seeds) against 1e-4 (1 seed): the can's ADD(-S) 12.2-22.4 % against 11.2 %, the mean "
        "4.2-6.4 % against 3.8 %; 1e-3 gave 3.0 %.",
    )
    warmup_steps: int = Field(
        20, ge=0, description="linear warm-up steps (from lr * 0.01; at most a fifth of the run)."
    )
    schedule: Literal["constant", "cosine"] = Field(
        "constant",
        description="lr after the warm-up: constant | cosine (to lr * final_lr_ratio at the last step, as "
        "the upper-bound student's pretraining). On make selfsup-cpu (with the box search), three seeds "
        "each: can 12.2 / 16.3 / 12.2 % constant against 17.3 / 8.2 / 10.2 % cosine, bottle 18.6 / 20.6 / "
        "10.8 against 21.6 / 14.7 / 11.8 %: no difference beyond the seed spread.",
    )
    final_lr_ratio: float = Field(0.0, ge=0, description="cosine: final lr as a fraction of the peak lr.")
    w_pseudo: float = Field(
        1.0, ge=0, description="weight of the pseudo-pose term (point matching against the teacher's pose)."
    )
    pseudo_loss: Literal["points", "disentangled"] = Field(
        "points",
        description="form of the pseudo-pose term: points (point matching of the full poses, in "
        "diameters) | disentangled (the pretraining's rotation point matching + SITE centre + SITE "
        "depth terms against the teacher's pose; training.selfsup.pose_disentangled).",
    )
    lambda_weighting: bool = Field(
        True,
        description="scale each sample's pseudo-pose term by lambda_1 from the teacher's self-consistency "
        "IoU (false: lambda_1 = 1).",
    )
    geo_min_cover: float = Field(
        0.3,
        ge=0,
        le=1,
        description="the mask and normal terms use a sample only where the teacher's mask covers at least "
        "this fraction of the silhouette rendered at the teacher's own pose (0: every sample). A nearly "
        "empty teacher mask (thin objects on an unseen domain) would otherwise push the student's object "
        "away from the camera.",
    )
    pseudo_translation: Literal["site", "box"] = Field(
        "site",
        description="the teacher's pseudo-label translation: site (its SITE output) | box (fitted to the "
        "detection box at its rotation, as predict --translation box).",
    )
    pseudo_rotation: Literal["net", "template", "aolp"] = Field(
        "net",
        description="the teacher's pseudo-label rotation: net (its own) | template | aolp (rendered views "
        "ranked by its maps and the measured AoLP, as predict --rotation).",
    )
    pseudo_template_min_score: float = Field(
        0.45,
        ge=-1,
        le=1,
        description="with pseudo_rotation template or aolp: keep the teacher's own rotation below this "
        "match score (predict --template-min-score).",
    )
    pseudo_box_search: bool = Field(
        True,
        description="run the teacher on 7 crops of each detection (its own, box scaled by 0.85 and 1.15, "
        "shifted by +-10 % of its width or height) and keep the pose whose rendered silhouette agrees best "
        "with the teacher's mask of that crop (the highest self-consistency IoU, which lambda_1 then maps); "
        "false: the detection's crop only. The mask and normal targets are always the detection's crop's.",
    )
    # 0.3 / 0.7 rather than 0.5 / 0.9: on make selfsup-cpu the stricter mapping left a mean lambda_1 of
    # 0.2, and fine-tuning on GT poses with it gained nothing either -- too few effective samples
    # (docs/selfsup.md, "what limits the fine-tuning — lambda_1's sample budget")
    iou_lo: float = Field(0.3, ge=0, le=1, description="self-consistency IoU at which lambda_1 is 0.")
    iou_hi: float = Field(0.7, ge=0, le=1, description="self-consistency IoU from which lambda_1 is 1.")
    w_mask: float = Field(
        1.0, ge=0, description="weight of the mask term (rendered silhouette vs the teacher's mask)."
    )
    w_normal: float = Field(
        0.0, ge=0, description="weight of the normal term (1 - cos of rendered vs the teacher's normals)."
    )
    w_physics: float = Field(
        1.0, ge=0, description="weight of L_physics (measured DoLP vs the DoP the rendered normals imply)."
    )
    w_aolp: float = Field(
        0.0, ge=0, description="weight of the AoLP term (DoLP-weighted pi-periodic distance)."
    )
    min_score: float = Field(
        0.3, ge=0, le=1, description="detections scoring below this are not fine-tuned on."
    )
    ema_decay: float = Field(
        0.0,
        ge=0,
        lt=1,
        description="0: the pseudo-pose targets are the frozen teacher's; > 0: an EMA teacher (mean teacher) "
        "- the targets are the poses of an exponential moving average of the student with this decay "
        "(lambda_1 still from the teacher's self-consistency).",
    )
    average_last: float = Field(
        0.5,
        ge=0,
        le=1,
        description="> 0: also write checkpoints/average.pt, the student's weights averaged uniformly over "
        "this final fraction of the steps (stochastic weight averaging: at a constant lr the last step's "
        "weights carry the noise of its last batches); 0: no average. best.pt stays the last step.",
    )
    best_per_object: bool = Field(
        True,
        description="only the highest-scoring detection of each object per frame (each object appears "
        "at most once in a frame).",
    )
    spp: int = Field(4, ge=1, description="samples per pixel of the rendered silhouettes.")
    seed: int = Field(0, description="seed of the data order and the silhouettes' samples.")
    log_every: int = Field(10, ge=1, description="write metrics.jsonl / TensorBoard every N steps.")
    ckpt_every: int = Field(100, ge=1, description="write checkpoints/last.pt every N steps.")
    workers: int = Field(0, ge=0, description="DataLoader worker processes.")
    threads: int = Field(
        0, ge=0,
        description="CPU threads of torch and of Dr.Jit's renderer (0 = their defaults: one per core).",
    )  # fmt: skip
    device: Device = Field("auto", description="cpu | cuda | auto (cuda when available).")

    @model_validator(mode="after")
    def _consistent(self) -> FinetuneConfig:
        if self.iou_lo >= self.iou_hi:
            raise _Invalid("iou_hi", f"must be > iou_lo = {self.iou_lo}, got {self.iou_hi}")
        if not any((self.w_pseudo, self.w_mask, self.w_normal, self.w_physics, self.w_aolp)):
            raise _Invalid("w_pseudo", "every loss weight is 0: nothing to train on")
        return self


SECTIONS: dict[str, type[_Section]] = {
    "model": ModelConfig,
    "loss": LossConfig,
    "optim": OptimConfig,
    "train": TrainConfig,
}


def groups_for(c: int) -> int:
    """GroupNorm group count used for a layer of c channels (32, or fewer for thin layers); always
    divides c, so every channel count >= 1 is valid under norm=group."""
    for g in (32, 16, 8, 4, 2, 1):
        if c % g == 0 and c // g >= 2 or g == 1:
            return g
    return 1


# ------------------------------------------------------------------------------------ error messages

_BOUNDS = {"greater_than_equal": ">=", "greater_than": ">", "less_than_equal": "<=", "less_than": "<"}
# pydantic's strict type errors -> the type named in "expected TYPE, got VALUE"
_TYPES = {
    "int_type": "int",
    "float_type": "float",
    "bool_type": "bool",
    "string_type": "str",
    "tuple_type": "tuple",
    "model_type": "mapping",
}


def _config_error(e: ValidationError, cls: type[_Section] = PretrainConfig) -> ConfigError:
    """The first error of pydantic's ValidationError for ``cls`` as a one-line ConfigError in this
    module's wording, with the dotted key path (``train.objects[0]``) set as ``key_path``."""
    err = e.errors()[0]
    kind, loc, got, ctx = err["type"], list(err["loc"]), err.get("input"), err.get("ctx") or {}
    cause = ctx.get("error")
    if isinstance(cause, ConfigError):  # from a nested section's own __init__: already translated
        return cause
    shown = list(got) if isinstance(got, tuple) else got  # JSON's view: the list the user gave
    if isinstance(cause, _Invalid):
        loc, reason = [*loc, cause.field], cause.reason
    elif kind == "extra_forbidden":
        reason = "unknown config key"
    elif kind == "literal_error":
        reason = f"must be one of {_choices(cls, loc)}, got {got!r}"
    elif kind in _BOUNDS:
        bound = next(iter(ctx.values()))  # as declared; ge=0 on a float field reads "0", not "0.0"
        reason = f"must be {_BOUNDS[kind]} {bound:g}, got {got!r}"
    elif kind in _TYPES:
        reason = f"expected {_TYPES[kind]}, got {got!r}"
    elif kind == "too_short" or kind == "missing" and loc and isinstance(loc[-1], int):
        loc = loc[:-1] if kind == "missing" else loc  # a fixed-length tuple given too few items
        reason = f"too few items, got {shown!r}"
    elif kind == "too_long":
        reason = f"at most {ctx['max_length']} items, got {shown!r}"
    else:
        reason = str(cause) if cause is not None else err["msg"]
    path = ""
    for part in [*([cls.SECTION] if cls.SECTION else []), *loc]:
        path += f"[{part}]" if isinstance(part, int) else f"{'.' if path else ''}{part}"
    return ConfigError(reason, path or None)


def _choices(cls: type[BaseModel], loc: list) -> tuple:
    """The Literal choices of the field at ``loc`` under ``cls``."""
    for name in loc[:-1]:
        cls = cls.model_fields[name].annotation
    return get_args(cls.model_fields[loc[-1]].annotation)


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
            # few steps from scratch: the pose terms' gradient through Patch-PnP slowed the maps down
            # (119 crops, 400 steps: L_xyz 0.52 end to end vs 0.31 detached, mask BCE 0.23 vs 0.17)
            pnp_input_grad=0.0,
        ),
        # a small net from scratch and few steps: Adam 1e-3 (PPP-Net's 2e-4 is for ImageNet-initialised
        # ResNet-34s over 200 epochs); at 1e-3, 16 fixed crops overfit in 200 steps
        optim=OptimConfig(lr=1e-3, schedule="cosine", warmup_steps=50),
        # 1500 steps x 8 crops: ~20-40 min at the 5-11 samples/s measured on 1 CPU core; then the
        # Patch-PnP refit on the frozen maps of 4 DZI draws per crop, 6000 x 32, reading the box (~8 min
        # on 2 cores; make teacher-cpu's test ADD(-S) 4.7 -> 17.7 %, ad_gt_t 19.8 -> 47.9 %; without
        # the box 13.2 %, with 1 draw and 3000 steps 11.3 %)
        train=TrainConfig(
            batch_size=8,
            epochs=20,
            max_steps=1500,
            workers=1,
            log_every=10,
            ckpt_every=200,
            head_refit_steps=6000,
            head_refit_batch=32,
            head_refit_draws=4,
        ),
    )


def _variant(base: PretrainConfig, preset: str, changes: dict[str, Any]) -> PretrainConfig:
    """``base`` renamed to ``preset`` with dotted-key changes (validated together)."""
    return from_dict({**to_dict(base), "preset": preset}, changes)


def _cpu_roi96() -> PretrainConfig:
    # cpu-small at a 96 px ROI (24 x 24 outputs): a thin object (fork, knife) covers ~11 output pixels
    # of cpu-small's 16 x 16 and 2.25x as many here; ~2.25x the network cost per crop
    return _variant(_cpu_small(), "cpu-roi96", {"model.input_size": 96, "model.output_size": 24})


def _student_cpu() -> PretrainConfig:
    # the lightweight student at cpu-small's ROI: one fused encoder, no decoder, no Patch-PnP
    # (its outputs and targets are the teacher's rot6d + SITE)
    changes = {"model.kind": "student", "model.use_normals": False, "model.pnp_input_grad": 1.0}
    changes["train.head_refit_steps"] = 0  # no Patch-PnP to refit
    # the data pipeline bounds it, not the network (per crop, 1 thread: reading and cropping ~33 ms, the
    # forward 1.8 ms, L_R and backward 11.8 ms at 3000 model points, 3.2 ms at 500). Uncached, 1500 x 8
    # crops (~11 min) left L_R flat at ~0.68 and val ADD(-S) at 0.9 %; with 4 cached draws, 500 model
    # points and the box, 3000 x 32 crops (~17 min on 1 thread) reach val 9.4 %. One draw without
    # augmentation overfits (train ad_gt_t 73 %, test 24 %), hence several augmented draws.
    changes |= {"model.pnp_box": True, "train.cache_draws": 4, "train.model_points": 500}
    changes |= {"train.batch_size": 32, "train.max_steps": 3000, "train.val_every": 500}
    return _variant(_cpu_small(), "student-cpu", changes)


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
    # Test-sized cpu-small: 32 -> 8, two ResNet-18 stages, thinner layers, one short epoch.
    changes = {
        "model.stages": 2,
        "model.input_size": 32,
        "model.output_size": 8,
        "model.stem_channels": 4,
        "model.fused_channels": 8,
        "model.decoder_channels": 16,
        "model.pnp_channels": 16,
        "model.pnp_fc": (32, 32),
        "optim.warmup_steps": 0,
        "train.batch_size": 4,
        "train.epochs": 1,
        "train.max_steps": None,
        "train.workers": 0,
        "train.log_every": 1,
        "train.ckpt_every": 1000,
        "train.head_refit_steps": 0,
    }
    return _variant(_cpu_small(), "tiny", changes)


PRESETS = {
    "cpu-small": _cpu_small,
    "cpu-roi96": _cpu_roi96,
    "student-cpu": _student_cpu,
    "paper": _paper,
    "tiny": _tiny,
}


def resolve(preset: str, overrides: dict[str, Any] | None = None) -> PretrainConfig:
    """Preset + dotted overrides (``{"model.modality": "rgb"}``) -> validated config."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown {preset!r}, choose from {sorted(PRESETS)}", "preset")
    return _variant(PRESETS[preset](), preset, overrides or {})


def to_dict(cfg: PretrainConfig) -> dict:
    """Plain JSON types only (tuples become lists) so it fits checkpoints loaded with weights_only=True."""
    return cfg.model_dump(mode="json")


def from_dict(d: dict, overrides: dict[str, Any] | None = None) -> PretrainConfig:
    """Inverse of ``to_dict``, with dotted ``overrides`` (``{"train.epochs": 3}``) applied on top first;
    an unknown key or a bad value raises ConfigError naming it."""
    if isinstance(d, dict):  # sections copied: the caller's dict stays as it was
        d = {k: dict(v) if isinstance(v, dict) else v for k, v in d.items()}
    for key, value in (overrides or {}).items() if isinstance(d, dict) else ():
        section, _, name = key.partition(".")
        if section not in SECTIONS or not name:
            raise ConfigError("unknown config key", key)
        if not isinstance(d.setdefault(section, {}), dict):
            raise ConfigError(f"expected mapping, got {d[section]!r}", section)
        d[section][name] = value
    try:
        return PretrainConfig.model_validate(d)
    except ValidationError as e:
        raise _config_error(e) from None


def field_help(cls: type[BaseModel]) -> dict[str, str]:
    """{field name: help text} of a config section (its fields' descriptions)."""
    return {name: " ".join(f.description.split()) for name, f in cls.model_fields.items() if f.description}
