"""The scene-config schema: pydantic sections with their fields, bounds, docs and cross-checks.

Every field's ``description`` is its documentation (``schema_markdown()`` renders the table that
``scenes/README.md`` embeds). Validation is pure: it reads no files and asks nothing of the machine
(``datagen.preflight`` does that). Relative mesh paths resolve against ``base_dir`` from the
validation context. Units: lengths in metres, angles in degrees, mesh files in the unit given by
``unit``. A ``[lo, hi]`` range is drawn uniformly; a single number means a fixed value (lo = hi).
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationInfo, model_validator

from ..cameras import CAMERA_PRESETS, intrinsics_problem, resize_intrinsics
from ..materials import MATERIAL_PRESETS, MaterialError, resolve_material
from .types import (
    Bool,
    Choice,
    ChoiceList,
    ContinuousSymmetries,
    DiscreteSymmetries,
    Float,
    Int,
    Matrix3,
    Range,
    RGBRange,
    ScalarMap,
    Size2,
    SplitName,
    Str,
    Vec2,
    fail,
    non_empty_mapping,
)


class Section(BaseModel):
    """A config section: unknown keys are errors, defaults are validated (and filled) too."""

    model_config = ConfigDict(extra="forbid", validate_default=True, validate_assignment=False)


def _resolve(material: Any, key_path: str):
    """``resolve_material`` whose error becomes a validation error at ``key_path`` below the caller;
    its warning is given once the whole config is valid (``load_config``, with the full key path)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return resolve_material(material, key_path)
    except MaterialError as e:
        fail(e.key_path or "", e.reason)


# ------------------------------------------------------------------------------------ sections

# value types several sections share
AzimuthDeg = Range(ge=-720.0, le=720.0)
ElevationDeg = Range(ge=-90.0, le=90.0)
Colour = RGBRange(ge=0.0, le=1.0)  # linear RGB
PositiveMetres = Range(gt=0.0, le=100.0)


class SplitConfig(Section):
    scenes: Int = Field(description="number of scenes (BOP scene folders) in this split", ge=1)
    frames_per_scene: Int = Field(description="frames per scene (camera views of one object layout)", ge=1)


class DatasetConfig(Section):
    name: Str = Field("polar6d", description="dataset name (written to dataset.json)")
    seed: Int = Field(
        0, description="dataset seed: every draw derives from (seed, split, scene_id, im_id)", ge=0
    )
    splits: Annotated[dict[SplitName, SplitConfig], BeforeValidator(non_empty_mapping)] = Field(
        {"train": {"scenes": 1, "frames_per_scene": 1}},
        description="split name (lower case, e.g. train, test) -> {scenes, frames_per_scene}",
        json_schema_extra={"x-kind": "split_map"},
    )


class ColorConfig(Section):
    rgb: Colour | None = Field(
        None, description="linear RGB reflectance range [[r,g,b],[r,g,b]] (or one [r,g,b])"
    )
    hsv: RGBRange(ge=0.0, le=360.0) | None = Field(
        None, description="HSV range [[h,s,v],[h,s,v]], hue in degrees [0, 360], s and v in [0, 1]"
    )

    @model_validator(mode="after")
    def _one_of_rgb_hsv(self) -> ColorConfig:
        if (self.rgb is None) == (self.hsv is None):
            fail("", "give exactly one of 'rgb' or 'hsv'")
        if self.hsv is not None and any(x > 1.0 for x in (*self.hsv[0][1:], *self.hsv[1][1:])):
            fail("hsv", "saturation and value must be <= 1")
        return self


class MaterialConfig(Section):
    preset: Choice(MATERIAL_PRESETS, "preset") = Field(
        description="material preset (datagen/materials.py MATERIAL_PRESETS)"
    )
    roughness: Range(ge=0.0, le=1.0) | None = Field(
        None, description="GGX alpha range [lo, hi] (0 = smooth); default: the preset's"
    )
    ior: Range(ge=1.0, le=4.0) | None = Field(
        None, description="interior refractive index range (dielectric, pplastic); default: the preset's"
    )
    color: ColorConfig | None = Field(
        None, description="diffuse reflectance (pplastic, diffuse): {rgb: ...} or {hsv: ...}"
    )
    conductor: Str | None = Field(
        None, description="Mitsuba spectral conductor name (conductor presets), e.g. Al, Au, Cr"
    )
    allow_depolarising: Bool = Field(
        False, description="allow a BSDF that silently depolarises (rough/thin glass, diffuse); warns"
    )

    @model_validator(mode="after")
    def _fill_from_preset(self) -> MaterialConfig:
        r = _resolve(self, "")
        # the preset's ranges made explicit, so resolved() shows the ranges actually drawn from
        if r.roughness is not None:
            self.roughness = r.roughness
        if r.ior is not None:
            self.ior = r.ior
        if r.conductor is not None:
            self.conductor = r.conductor
        if r.color_rgb is not None or r.color_hsv is not None:
            self.color = ColorConfig(rgb=r.color_rgb, hsv=r.color_hsv)
        return self


class SymmetryConfig(Section):
    symmetries_discrete: DiscreteSymmetries = Field(
        [], description="BOP discrete symmetries: list of 16 numbers (row-major 4x4, t in mm)"
    )
    symmetries_continuous: ContinuousSymmetries = Field(
        [], description="BOP continuous symmetries: list of {axis: [3], offset: [3] mm}"
    )


class ObjectConfig(Section):
    obj_id: Int = Field(description="BOP object id (unique)", ge=1)
    name: Str | None = Field(
        None, description="built-in object (cup, teapot, can, fork, knife, bottle), or a label for a mesh"
    )
    mesh: Str | None = Field(
        None, description="mesh file (PLY/OBJ/STL...); relative paths are relative to the config file"
    )
    unit: Choice(("mm", "cm", "m")) = Field("mm", description="unit of the mesh file's coordinates")
    material: MaterialConfig | None = Field(
        None, description="material; default: the built-in's default preset (required for meshes)"
    )
    prior_eta: Float | None = Field(
        None,
        description=(
            "refractive index the physical priors use; default from the built-in, required for meshes"
        ),
        ge=1.0,
        le=5.0,
    )
    symmetry: SymmetryConfig | None = Field(
        None, description="BOP symmetries; default: the built-in's (none for meshes)"
    )
    count: Range(integer=True, ge=0, le=100) = Field((1, 1), description="instances per scene [lo, hi]")
    transparent: Bool | None = Field(
        None, description="object is transparent (for consumers); default: built-in's / dielectric material"
    )

    @model_validator(mode="after")
    def _fill_defaults(self, info: ValidationInfo) -> ObjectConfig:
        if self.mesh is None:
            self._fill_from_builtin()
        else:
            base_dir = (info.context or {}).get("base_dir") or Path.cwd()
            p = Path(os.path.expanduser(self.mesh))
            p = p if p.is_absolute() else Path(base_dir) / p
            self.mesh = str(p.resolve())  # path arithmetic only: the file is checked by preflight
            if self.name is None:
                self.name = p.stem
            if self.material is None:
                fail("material", "required for mesh objects")
            if self.prior_eta is None:
                fail("prior_eta", "required for mesh objects (the refractive index the priors assume)")
            if self.transparent is None:
                family = MATERIAL_PRESETS[self.material.preset].family
                self.transparent = family in ("dielectric", "thindielectric")
        return self

    def _fill_from_builtin(self) -> None:
        from ..assets import BUILTIN_OBJECTS

        if self.name is None:
            fail("", "give 'name' (a built-in object) or 'mesh' (a mesh file)")
        if self.name not in BUILTIN_OBJECTS:
            fail("name", f"unknown built-in object {self.name!r} (known: {', '.join(BUILTIN_OBJECTS)})")
        if self.unit != "mm":
            fail("unit", "only valid together with 'mesh' (built-ins are in mm)")
        d = BUILTIN_OBJECTS[self.name]
        if self.material is None:
            self.material = MaterialConfig(preset=d.default_material)
        if self.prior_eta is None:
            self.prior_eta = float(d.prior_eta)
        if self.transparent is None:
            self.transparent = bool(d.transparent)


_MATERIAL_LIST = ChoiceList(MATERIAL_PRESETS, "preset")


def _polarising_presets(materials: list[str]) -> None:
    for i, name in enumerate(materials):
        _resolve({"preset": name}, f"materials[{i}]")


class DistractorConfig(Section):
    count: Range(integer=True, ge=0, le=100) = Field(
        (0, 0), description="distractor primitives per scene [lo, hi] (not annotated)"
    )
    shapes: ChoiceList(("sphere", "box", "cylinder")) = Field(
        ["sphere", "box", "cylinder"], description="primitive kinds to draw from"
    )
    size: Range(gt=0.0, le=2.0) = Field((0.02, 0.06), description="largest dimension [lo, hi], metres")
    materials: _MATERIAL_LIST = Field(
        ["plastic_matte", "plastic_glossy", "black_plastic", "brushed_aluminium", "ceramic_glazed"],
        description="material presets to draw from",
    )

    @model_validator(mode="after")
    def _materials_polarise(self) -> DistractorConfig:
        _polarising_presets(self.materials)
        return self


class SupportConfig(Section):
    enabled: Bool = Field(True, description="put a table plane under the objects")
    size: Vec2(gt=0.0, le=100.0) = Field((1.0, 1.0), description="table extent [x, y], metres")
    height: Float = Field(0.0, description="table top height z, metres", ge=-10.0, le=10.0)
    material: MaterialConfig = Field({"preset": "wood"}, description="table material")


class BackgroundConfig(Section):
    walls: Range(integer=True, ge=0, le=4) = Field(
        (0, 0), description="vertical walls around the table per scene [lo, hi] (0..4)"
    )
    distance: PositiveMetres = Field(
        (0.8, 1.2), description="wall distance from the table centre [lo, hi], metres"
    )
    height: PositiveMetres = Field((0.8, 1.5), description="wall height [lo, hi], metres")
    materials: _MATERIAL_LIST = Field(
        ["paper_white", "plastic_matte"], description="wall material presets to draw from"
    )

    @model_validator(mode="after")
    def _materials_polarise(self) -> BackgroundConfig:
        _polarising_presets(self.materials)
        return self


class PlacementConfig(Section):
    area: Vec2(gt=0.0, le=100.0) = Field(
        (0.5, 0.5),
        description="placement area [x, y] centred on the table, metres (objects lie fully inside)",
    )
    min_gap: Float = Field(0.002, description="minimum distance between objects, metres", ge=0.0, le=1.0)
    max_tries: Int = Field(100, description="pose draws per instance before it counts as unplaceable", ge=1)
    max_layouts: Int = Field(10, description="whole-layout restarts before SamplingError", ge=1)


class CameraConfig(Section):
    preset: Choice(CAMERA_PRESETS, "camera preset") | None = Field(
        "IMX250_612x512",
        description="intrinsics preset (datagen/cameras.py CAMERA_PRESETS); exclusive with K",
    )
    K: Matrix3 | None = Field(
        None, description="explicit 3x3 intrinsics (pixels, square pixels, no skew), with resolution"
    )
    resolution: Size2() | None = Field(None, description="[width, height] of an explicit K")
    resize: Size2() | None = Field(
        None, description="render at [width, height]: uniform scale to cover + centre crop (K follows)"
    )
    distance: PositiveMetres = Field(
        (0.4, 0.7), description="camera distance to the look-at point [lo, hi], metres"
    )
    elevation: Range(ge=-89.0, le=89.0) = Field(
        (25.0, 65.0), description="camera elevation above the table plane [lo, hi], degrees"
    )
    azimuth: AzimuthDeg = Field((0.0, 360.0), description="camera azimuth about world z [lo, hi], degrees")
    roll: Range(ge=-180.0, le=180.0) = Field(
        (-10.0, 10.0), description="in-plane roll about the optical axis [lo, hi], degrees"
    )
    look_at_jitter: Float = Field(
        0.02, description="uniform jitter of the look-at point per axis (+-), metres", ge=0.0, le=10.0
    )
    visible_fraction: Float = Field(
        1.0,
        description=(
            "fraction of annotated objects whose centre must project inside the image (at least one always)"
        ),
        ge=0.0,
        le=1.0,
    )
    margin_px: Float = Field(
        0.0, description="those centres must lie this far inside the image border, pixels", ge=0.0
    )
    min_object_px: Float = Field(
        8.0,
        description="an object counts as seen only if its projected diameter is at least this, px",
        ge=0.0,
    )
    max_tries: Int = Field(
        100, description="camera draws per frame before SamplingError ('camera sees no object')", ge=1
    )

    @model_validator(mode="after")
    def _preset_or_K(self) -> CameraConfig:
        explicit = self.K is not None or self.resolution is not None
        if explicit and "preset" in self.model_fields_set and self.preset is not None:
            fail("preset", "give either 'preset' or 'K' + 'resolution', not both")
        if explicit:
            self.preset = None
            if self.K is None or self.resolution is None:
                fail("K" if self.K is None else "resolution", "'K' and 'resolution' go together")
            problem = intrinsics_problem(np.array(self.K), *self.resolution)
            if problem:
                fail("K", problem)
        elif self.preset is None:
            fail("preset", "give a preset or K + resolution")
        return self


class SkyConfig(Section):
    zenith: RGBRange(ge=0.0, le=1e6) = Field(
        ((0.35, 0.5, 0.8), (0.6, 0.75, 1.0)), description="zenith colour range (linear RGB)"
    )
    horizon: RGBRange(ge=0.0, le=1e6) = Field(
        ((0.8, 0.8, 0.8), (1.0, 1.0, 1.0)), description="horizon colour range"
    )
    ground: RGBRange(ge=0.0, le=1e6) = Field(
        ((0.15, 0.13, 0.1), (0.35, 0.3, 0.25)), description="below-horizon colour range"
    )
    intensity: Range(ge=0.0, le=1e6) = Field(
        (0.3, 0.8), description="overall sky radiance multiplier [lo, hi]"
    )
    exponent: Range(gt=0.0, le=100.0) = Field(
        (0.3, 1.0), description="gradient shape: colour = horizon + (zenith - horizon) sin(elev)^exponent"
    )


class SoftboxConfig(Section):
    count: Range(integer=True, ge=0, le=32) = Field((1, 3), description="soft boxes per scene [lo, hi]")
    width: Range(gt=0.0, lt=180.0) = Field((20.0, 50.0), description="angular width [lo, hi], degrees")
    height: Range(gt=0.0, lt=180.0) = Field((10.0, 30.0), description="angular height [lo, hi], degrees")
    elevation: ElevationDeg = Field((15.0, 70.0), description="centre elevation [lo, hi], degrees")
    azimuth: AzimuthDeg = Field((0.0, 360.0), description="centre azimuth [lo, hi], degrees")
    intensity: Range(ge=0.0, le=1e6) = Field((2.0, 6.0), description="radiance [lo, hi]")
    color: Colour = Field(
        ((0.9, 0.9, 0.9), (1.0, 1.0, 1.0)), description="colour range (multiplies intensity)"
    )


class BlobConfig(Section):
    count: Range(integer=True, ge=0, le=32) = Field(
        (0, 2), description="small intense sources (sun, bulbs) per scene [lo, hi]"
    )
    radius: Range(gt=0.0, le=45.0) = Field(
        (2.0, 4.0), description="angular radius [lo, hi], degrees (>= one envmap pixel)"
    )
    elevation: ElevationDeg = Field((20.0, 80.0), description="elevation [lo, hi], degrees")
    azimuth: AzimuthDeg = Field((0.0, 360.0), description="azimuth [lo, hi], degrees")
    intensity: Range(ge=0.0, le=1e7) = Field((30.0, 150.0), description="radiance [lo, hi]")
    color: Colour = Field(((0.95, 0.9, 0.8), (1.0, 1.0, 1.0)), description="colour range")


class EnvmapConfig(Section):
    resolution: Size2(le=8192) = Field((128, 256), description="envmap [height, width] in pixels")
    scale: Range(ge=0.0, le=1e6) = Field((1.0, 1.0), description="Mitsuba envmap scale [lo, hi]")
    rotation: AzimuthDeg = Field((0.0, 360.0), description="yaw of the map about world z [lo, hi], degrees")
    rotate_per_frame: Bool = Field(False, description="redraw the yaw every frame (else once per scene)")
    sky: SkyConfig = Field({}, description="sky gradient")
    softboxes: SoftboxConfig = Field({}, description="bright rectangles (studio soft boxes, windows)")
    blobs: BlobConfig = Field({}, description="small intense discs (reflections' highlights)")

    @model_validator(mode="after")
    def _blobs_cover_a_pixel(self) -> EnvmapConfig:
        He, We = self.resolution
        if He < 4 or We < 8:
            fail("resolution", f"need at least [4, 8], got {list(self.resolution)}")
        px_deg = 180.0 / (He - 1)
        if self.blobs.count[1] > 0 and self.blobs.radius[0] < px_deg:
            fail("blobs.radius", f"must be >= one envmap pixel ({px_deg:.2f} deg at height {He})")
        return self


class LightConfig(Section):
    type: Choice(("point", "area")) = Field(description="point or area (a rectangle facing the objects)")
    count: Range(integer=True, ge=0, le=32) = Field(
        (1, 1), description="lights of this kind per scene [lo, hi]"
    )
    distance: PositiveMetres = Field(
        (0.6, 1.5), description="distance from the objects' centre [lo, hi], metres"
    )
    elevation: ElevationDeg = Field((30.0, 80.0), description="elevation [lo, hi], degrees")
    azimuth: AzimuthDeg = Field((0.0, 360.0), description="azimuth [lo, hi], degrees")
    intensity: Range(ge=0.0, le=1e7) = Field(
        (1.0, 3.0), description="point: intensity (irradiance x d^2); area: radiance [lo, hi]"
    )
    color: Colour = Field(((1.0, 1.0, 1.0), (1.0, 1.0, 1.0)), description="colour range")
    size: PositiveMetres = Field((0.1, 0.3), description="area light side [lo, hi], metres (area only)")


class LightingConfig(Section):
    envmap: EnvmapConfig | None = Field({}, description="the scene's one environment emitter (null: none)")
    lights: list[LightConfig] = Field([], description="extra point / area lights")


class SensorConfig(Section):
    preset: Str = Field(description="polarisation camera model (polarimetry.sensor.CAMERA_PRESETS)")
    overrides: ScalarMap = Field({}, description="CameraModel fields to override, e.g. {read_noise_e: 3.0}")
    raw: Bool = Field(True, description="also write raw/ sensor mosaics")

    @model_validator(mode="after")
    def _camera_model_valid(self) -> SensorConfig:
        from polarimetry.sensor import CAMERA_PRESETS as SENSORS
        from polarimetry.sensor import CameraModel, camera_dict_problem

        if self.preset not in SENSORS:
            fail("preset", f"unknown sensor preset {self.preset!r} (known: {', '.join(SENSORS)})")
        camera = {**SENSORS[self.preset].to_dict(), **self.overrides}
        problem = camera_dict_problem(camera)
        if problem is None:
            return self
        if problem.kind == "unknown":
            names = ", ".join(f.name for f in dataclasses.fields(CameraModel))
            fail(f"overrides.{problem.field}", f"unknown CameraModel field (known: {names})")
        fail(f"overrides.{problem.field}", f"{problem.reason}, got {camera[problem.field]!r}")


class RenderConfig(Section):
    variant: Str = Field(
        "llvm_ad_spectral_polarized", description="Mitsuba variant (LLVM spectral polarised only)"
    )
    spp: Int = Field(64, description="samples per pixel", ge=1, le=1 << 16)
    max_depth: Int = Field(8, description="path length limit (-1: unlimited)", ge=-1, le=1024)
    memory_limit_gb: Float | None = Field(
        None, description="render-buffer budget, GiB (null: the machine's physical RAM)", gt=0.0
    )

    @model_validator(mode="after")
    def _llvm_polarised(self) -> RenderConfig:
        if not (self.variant.startswith("llvm_") and self.variant.endswith("spectral_polarized")):
            fail(
                "variant",
                f"only LLVM spectral polarised variants are allowed (llvm_ad_spectral_polarized), "
                f"got {self.variant!r}",
            )
        if self.max_depth == 0:
            fail("max_depth", "must be >= 1 or -1 (unlimited)")
        return self


class SceneConfig(Section):
    """A validated scene config (``load_config`` builds it; mesh paths are absolute)."""

    objects: list[ObjectConfig] = Field(description="annotated objects (at least one)")
    dataset: DatasetConfig = Field({}, description="name, seed and splits")
    distractors: DistractorConfig = Field({}, description="non-annotated primitives")
    support: SupportConfig = Field({}, description="the table")
    background: BackgroundConfig = Field({}, description="walls")
    placement: PlacementConfig = Field({}, description="object placement")
    camera: CameraConfig = Field({}, description="intrinsics and viewpoints")
    lighting: LightingConfig = Field({}, description="environment map and lights")
    sensor: SensorConfig | None = Field(None, description="polarisation sensor model (null: none, no raw/)")
    render: RenderConfig = Field({}, description="Mitsuba settings")

    @model_validator(mode="after")
    def _consistent(self) -> SceneConfig:
        if not self.objects:
            fail("objects", "need at least one object")
        seen: dict[int, int] = {}
        for i, o in enumerate(self.objects):
            if o.obj_id in seen:
                fail(f"objects[{i}].obj_id", f"duplicate obj_id {o.obj_id} (also objects[{seen[o.obj_id]}])")
            seen[o.obj_id] = i
        if sum(o.count[1] for o in self.objects) < 1:
            fail("objects", "every object has count hi = 0: nothing to annotate")
        if self.support.enabled and any(a > s for a, s in zip(self.placement.area, self.support.size)):
            fail(
                "placement.area",
                f"{list(self.placement.area)} is larger than support.size {list(self.support.size)}",
            )
        if self.sensor is not None:
            _, W, H = self.intrinsics()
            from polarimetry.sensor import CAMERA_PRESETS as SENSORS

            block = SENSORS[self.sensor.preset].mosaic_pattern.block
            if W % block or H % block:
                fail(
                    "camera.resolution",
                    f"{W}x{H}: width and height must be multiples of {block} for the "
                    f"{self.sensor.preset} mosaic (sensor.preset)",
                )
        return self

    def resolved(self) -> dict:
        """JSON-able dict with every default filled and mesh paths absolute (load_config round-trips it)."""
        return self.model_dump(mode="json")

    def intrinsics(self) -> tuple[np.ndarray, int, int]:
        """(K (3, 3) float64, width, height) the frames are rendered with."""
        return camera_intrinsics(self.camera)

    def sensor_camera_dict(self) -> dict | None:
        """The ``polarimetry.sensor.CameraModel`` dict of the sensor section (preset + overrides, in
        ``CameraModel.to_dict``'s normal form, as dataset.json records it), or None. The section was
        validated at load (``SensorConfig``), so it converts."""
        if self.sensor is None:
            return None
        from polarimetry.sensor import CAMERA_PRESETS as SENSORS
        from polarimetry.sensor import CameraModel

        camera = {**SENSORS[self.sensor.preset].to_dict(), **self.sensor.overrides}
        return CameraModel.from_dict(camera).to_dict()

    def with_seed(self, seed: int) -> SceneConfig:
        """The same config with another dataset seed (validated again)."""
        from .loading import load_config

        d = self.resolved()
        d["dataset"]["seed"] = seed
        return load_config(d)


def camera_intrinsics(c: CameraConfig) -> tuple[np.ndarray, int, int]:
    """(K (3, 3) float64, width, height) of a camera section, after ``resize``."""
    if c.preset is not None:
        p = CAMERA_PRESETS[c.preset]
        K, W, H = p.K(), p.width, p.height
    else:
        K, (W, H) = np.array(c.K, dtype=np.float64), c.resolution
    if c.resize is not None:
        K = resize_intrinsics(K, W, H, *c.resize)
        W, H = c.resize
    return K, int(W), int(H)
