"""Scene configs: a dataclass schema, strict YAML loading, defaults, hashing.

Every field is declared with ``_f(doc, default, kind=..., bounds)``: the ``doc`` strings are the
documentation (``schema_markdown()`` renders them; ``scenes/README.md`` is checked against it).
``load_config`` accepts a YAML path or a dict and rejects unknown keys, wrong types, out-of-range
values and inconsistent combinations with a ``ConfigError`` whose message starts with the key
path, e.g. ``objects[1].material.preset: unknown preset 'alumnium' (known: ...)``.

Units: lengths in metres, angles in degrees, mesh files in the unit given by ``unit``.
A ``[lo, hi]`` range is drawn uniformly; a single number means a fixed value (lo = hi).
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import os
import re
from collections.abc import Callable, Mapping
from dataclasses import MISSING, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from polar6d.errors import Polar6dError

from .cameras import CAMERA_PRESETS, intrinsics_problem, resize_intrinsics
from .materials import MATERIAL_PRESETS, MaterialError, resolve_material


class ConfigError(Polar6dError):
    """A bad scene config; the message starts with the key path (``camera.K: ...``)."""


_REQUIRED = MISSING
# render buffer estimate: film channels (R, G, B, 12 Stokes, weight) x float32 per sample in flight
RENDER_CHANNELS = 16
RENDER_BYTES_PER_VALUE = 4
BUILTIN_NAMES_FALLBACK = ("cup", "teapot", "can", "fork", "knife", "bottle")
SENSOR_PRESETS_FALLBACK = ("IMX250MZR", "IMX250MYR", "ideal_mono", "ideal_rgb")
_SPLIT_NAME = re.compile(r"^[a-z][a-z0-9_]*$")


def _f(doc: str, default: Any = _REQUIRED, *, kind: str, nullable: bool = False, **meta):
    """A schema field. ``kind`` picks the parser; ``meta``: ge, gt, le, lt, choices, item."""
    md = {"doc": doc, "kind": kind, "nullable": nullable, **meta}
    if default is _REQUIRED:
        return field(metadata=md)
    if isinstance(default, list | dict) or dataclasses.is_dataclass(default):
        return field(default_factory=lambda d=default: copy.deepcopy(d), metadata=md)
    return field(default=default, metadata=md)


# --------------------------------------------------------------------------------------- schema


@dataclass
class SplitConfig:
    scenes: int = _f("number of scenes (BOP scene folders) in this split", kind="int", ge=1)
    frames_per_scene: int = _f("frames per scene (camera views of one object layout)", kind="int", ge=1)


@dataclass
class DatasetConfig:
    name: str = _f("dataset name (written to dataset.json)", "polar6d", kind="str")
    seed: int = _f(
        "dataset seed: every draw derives from (seed, split, scene_id, im_id)", 0, kind="int", ge=0
    )
    splits: dict = _f(
        "split name (lower case, e.g. train, test) -> {scenes, frames_per_scene}",
        {"train": SplitConfig(1, 1)},
        kind="split_map",
    )


@dataclass
class ColorConfig:
    rgb: tuple | None = _f(
        "linear RGB reflectance range [[r,g,b],[r,g,b]] (or one [r,g,b])",
        None,
        kind="rgb_range",
        nullable=True,
        ge=0.0,
        le=1.0,
    )
    hsv: tuple | None = _f(
        "HSV range [[h,s,v],[h,s,v]], hue in degrees [0, 360], s and v in [0, 1]",
        None,
        kind="rgb_range",
        nullable=True,
        ge=0.0,
        le=360.0,
    )


@dataclass
class MaterialConfig:
    preset: str = _f(
        "material preset (datagen/materials.py MATERIAL_PRESETS)",
        kind="choice",
        choices=lambda: list(MATERIAL_PRESETS),
        what="preset",
    )
    roughness: tuple | None = _f(
        "GGX alpha range [lo, hi] (0 = smooth); default: the preset's",
        None,
        kind="range",
        nullable=True,
        ge=0.0,
        le=1.0,
    )
    ior: tuple | None = _f(
        "interior refractive index range (dielectric, pplastic); default: the preset's",
        None,
        kind="range",
        nullable=True,
        ge=1.0,
        le=4.0,
    )
    color: ColorConfig | None = _f(
        "diffuse reflectance (pplastic, diffuse): {rgb: ...} or {hsv: ...}",
        None,
        kind="section",
        item=ColorConfig,
        nullable=True,
    )
    conductor: str | None = _f(
        "Mitsuba spectral conductor name (conductor presets), e.g. Al, Au, Cr",
        None,
        kind="str",
        nullable=True,
    )
    allow_depolarising: bool = _f(
        "allow a BSDF that silently depolarises (rough/thin glass, diffuse); warns", False, kind="bool"
    )


@dataclass
class SymmetryConfig:
    symmetries_discrete: list = _f(
        "BOP discrete symmetries: list of 16 numbers (row-major 4x4, t in mm)", [], kind="sym_discrete"
    )
    symmetries_continuous: list = _f(
        "BOP continuous symmetries: list of {axis: [3], offset: [3] mm}", [], kind="sym_continuous"
    )


@dataclass
class ObjectConfig:
    obj_id: int = _f("BOP object id (unique)", kind="int", ge=1)
    name: str | None = _f(
        "built-in object (cup, teapot, can, fork, knife, bottle), or a label for a mesh",
        None,
        kind="str",
        nullable=True,
    )
    mesh: str | None = _f(
        "mesh file (PLY/OBJ/STL...); relative paths are relative to the config file",
        None,
        kind="str",
        nullable=True,
    )
    unit: str = _f("unit of the mesh file's coordinates", "mm", kind="choice", choices=["mm", "cm", "m"])
    material: MaterialConfig | None = _f(
        "material; default: the built-in's default preset (required for meshes)",
        None,
        kind="section",
        item=MaterialConfig,
        nullable=True,
    )
    prior_eta: float | None = _f(
        "refractive index the physical priors use; default from the built-in, required for meshes",
        None,
        kind="float",
        nullable=True,
        ge=1.0,
        le=5.0,
    )
    symmetry: SymmetryConfig | None = _f(
        "BOP symmetries; default: the built-in's (none for meshes)",
        None,
        kind="section",
        item=SymmetryConfig,
        nullable=True,
    )
    count: tuple = _f("instances per scene [lo, hi]", (1, 1), kind="int_range", ge=0, le=100)
    transparent: bool | None = _f(
        "object is transparent (for consumers); default: built-in's / dielectric material",
        None,
        kind="bool",
        nullable=True,
    )


@dataclass
class DistractorConfig:
    count: tuple = _f(
        "distractor primitives per scene [lo, hi] (not annotated)", (0, 0), kind="int_range", ge=0, le=100
    )
    shapes: list = _f(
        "primitive kinds to draw from",
        ["sphere", "box", "cylinder"],
        kind="str_list",
        choices=["sphere", "box", "cylinder"],
    )
    size: tuple = _f("largest dimension [lo, hi], metres", (0.02, 0.06), kind="range", gt=0.0, le=2.0)
    materials: list = _f(
        "material presets to draw from",
        ["plastic_matte", "plastic_glossy", "black_plastic", "brushed_aluminium", "ceramic_glazed"],
        kind="str_list",
        choices=lambda: list(MATERIAL_PRESETS),
        what="preset",
    )


@dataclass
class SupportConfig:
    enabled: bool = _f("put a table plane under the objects", True, kind="bool")
    size: tuple = _f("table extent [x, y], metres", (1.0, 1.0), kind="vec2", gt=0.0, le=100.0)
    height: float = _f("table top height z, metres", 0.0, kind="float", ge=-10.0, le=10.0)
    material: MaterialConfig = _f(
        "table material", MaterialConfig("wood"), kind="section", item=MaterialConfig
    )


@dataclass
class BackgroundConfig:
    walls: tuple = _f(
        "vertical walls around the table per scene [lo, hi] (0..4)", (0, 0), kind="int_range", ge=0, le=4
    )
    distance: tuple = _f(
        "wall distance from the table centre [lo, hi], metres", (0.8, 1.2), kind="range", gt=0.0, le=100.0
    )
    height: tuple = _f("wall height [lo, hi], metres", (0.8, 1.5), kind="range", gt=0.0, le=100.0)
    materials: list = _f(
        "wall material presets to draw from",
        ["paper_white", "plastic_matte"],
        kind="str_list",
        choices=lambda: list(MATERIAL_PRESETS),
        what="preset",
    )


@dataclass
class PlacementConfig:
    area: tuple = _f(
        "placement area [x, y] centred on the table, metres (objects lie fully inside)",
        (0.5, 0.5),
        kind="vec2",
        gt=0.0,
        le=100.0,
    )
    min_gap: float = _f("minimum distance between objects, metres", 0.002, kind="float", ge=0.0, le=1.0)
    max_tries: int = _f("pose draws per instance before it counts as unplaceable", 100, kind="int", ge=1)
    max_layouts: int = _f("whole-layout restarts before SamplingError", 10, kind="int", ge=1)


@dataclass
class CameraConfig:
    preset: str | None = _f(
        "intrinsics preset (datagen/cameras.py CAMERA_PRESETS); exclusive with K",
        "IMX250_612x512",
        kind="choice",
        nullable=True,
        choices=lambda: list(CAMERA_PRESETS),
        what="camera preset",
    )
    K: list | None = _f(
        "explicit 3x3 intrinsics (pixels, square pixels, no skew), with resolution",
        None,
        kind="matrix3",
        nullable=True,
    )
    resolution: tuple | None = _f("[width, height] of an explicit K", None, kind="size2", nullable=True)
    resize: tuple | None = _f(
        "render at [width, height]: uniform scale to cover + centre crop (K follows)",
        None,
        kind="size2",
        nullable=True,
    )
    distance: tuple = _f(
        "camera distance to the look-at point [lo, hi], metres", (0.4, 0.7), kind="range", gt=0.0, le=100.0
    )
    elevation: tuple = _f(
        "camera elevation above the table plane [lo, hi], degrees",
        (25.0, 65.0),
        kind="range",
        ge=-89.0,
        le=89.0,
    )
    azimuth: tuple = _f(
        "camera azimuth about world z [lo, hi], degrees", (0.0, 360.0), kind="range", ge=-720.0, le=720.0
    )
    roll: tuple = _f(
        "in-plane roll about the optical axis [lo, hi], degrees",
        (-10.0, 10.0),
        kind="range",
        ge=-180.0,
        le=180.0,
    )
    look_at_jitter: float = _f(
        "uniform jitter of the look-at point per axis (+-), metres", 0.02, kind="float", ge=0.0, le=10.0
    )
    visible_fraction: float = _f(
        "fraction of annotated objects whose centre must project inside the image (at least one always)",
        1.0,
        kind="float",
        ge=0.0,
        le=1.0,
    )
    margin_px: float = _f(
        "those centres must lie this far inside the image border, pixels", 0.0, kind="float", ge=0.0
    )
    min_object_px: float = _f(
        "an object counts as seen only if its projected diameter is at least this, px",
        8.0,
        kind="float",
        ge=0.0,
    )
    max_tries: int = _f(
        "camera draws per frame before SamplingError ('camera sees no object')", 100, kind="int", ge=1
    )


@dataclass
class SkyConfig:
    zenith: tuple = _f(
        "zenith colour range (linear RGB)",
        ((0.35, 0.5, 0.8), (0.6, 0.75, 1.0)),
        kind="rgb_range",
        ge=0.0,
        le=1e6,
    )
    horizon: tuple = _f(
        "horizon colour range", ((0.8, 0.8, 0.8), (1.0, 1.0, 1.0)), kind="rgb_range", ge=0.0, le=1e6
    )
    ground: tuple = _f(
        "below-horizon colour range", ((0.15, 0.13, 0.1), (0.35, 0.3, 0.25)), kind="rgb_range", ge=0.0, le=1e6
    )
    intensity: tuple = _f(
        "overall sky radiance multiplier [lo, hi]", (0.3, 0.8), kind="range", ge=0.0, le=1e6
    )
    exponent: tuple = _f(
        "gradient shape: colour = horizon + (zenith - horizon) sin(elev)^exponent",
        (0.3, 1.0),
        kind="range",
        gt=0.0,
        le=100.0,
    )


@dataclass
class SoftboxConfig:
    count: tuple = _f("soft boxes per scene [lo, hi]", (1, 3), kind="int_range", ge=0, le=32)
    width: tuple = _f("angular width [lo, hi], degrees", (20.0, 50.0), kind="range", gt=0.0, lt=180.0)
    height: tuple = _f("angular height [lo, hi], degrees", (10.0, 30.0), kind="range", gt=0.0, lt=180.0)
    elevation: tuple = _f("centre elevation [lo, hi], degrees", (15.0, 70.0), kind="range", ge=-90.0, le=90.0)
    azimuth: tuple = _f("centre azimuth [lo, hi], degrees", (0.0, 360.0), kind="range", ge=-720.0, le=720.0)
    intensity: tuple = _f("radiance [lo, hi]", (2.0, 6.0), kind="range", ge=0.0, le=1e6)
    color: tuple = _f(
        "colour range (multiplies intensity)",
        ((0.9, 0.9, 0.9), (1.0, 1.0, 1.0)),
        kind="rgb_range",
        ge=0.0,
        le=1.0,
    )


@dataclass
class BlobConfig:
    count: tuple = _f(
        "small intense sources (sun, bulbs) per scene [lo, hi]", (0, 2), kind="int_range", ge=0, le=32
    )
    radius: tuple = _f(
        "angular radius [lo, hi], degrees (>= one envmap pixel)", (2.0, 4.0), kind="range", gt=0.0, le=45.0
    )
    elevation: tuple = _f("elevation [lo, hi], degrees", (20.0, 80.0), kind="range", ge=-90.0, le=90.0)
    azimuth: tuple = _f("azimuth [lo, hi], degrees", (0.0, 360.0), kind="range", ge=-720.0, le=720.0)
    intensity: tuple = _f("radiance [lo, hi]", (30.0, 150.0), kind="range", ge=0.0, le=1e7)
    color: tuple = _f("colour range", ((0.95, 0.9, 0.8), (1.0, 1.0, 1.0)), kind="rgb_range", ge=0.0, le=1.0)


@dataclass
class EnvmapConfig:
    resolution: tuple = _f("envmap [height, width] in pixels", (128, 256), kind="size2", le=8192)
    scale: tuple = _f("Mitsuba envmap scale [lo, hi]", (1.0, 1.0), kind="range", ge=0.0, le=1e6)
    rotation: tuple = _f(
        "yaw of the map about world z [lo, hi], degrees", (0.0, 360.0), kind="range", ge=-720.0, le=720.0
    )
    rotate_per_frame: bool = _f("redraw the yaw every frame (else once per scene)", False, kind="bool")
    sky: SkyConfig = _f("sky gradient", SkyConfig(), kind="section", item=SkyConfig)
    softboxes: SoftboxConfig = _f(
        "bright rectangles (studio soft boxes, windows)", SoftboxConfig(), kind="section", item=SoftboxConfig
    )
    blobs: BlobConfig = _f(
        "small intense discs (reflections' highlights)", BlobConfig(), kind="section", item=BlobConfig
    )


@dataclass
class LightConfig:
    type: str = _f("point or area (a rectangle facing the objects)", kind="choice", choices=["point", "area"])
    count: tuple = _f("lights of this kind per scene [lo, hi]", (1, 1), kind="int_range", ge=0, le=32)
    distance: tuple = _f(
        "distance from the objects' centre [lo, hi], metres", (0.6, 1.5), kind="range", gt=0.0, le=100.0
    )
    elevation: tuple = _f("elevation [lo, hi], degrees", (30.0, 80.0), kind="range", ge=-90.0, le=90.0)
    azimuth: tuple = _f("azimuth [lo, hi], degrees", (0.0, 360.0), kind="range", ge=-720.0, le=720.0)
    intensity: tuple = _f(
        "point: intensity (irradiance x d^2); area: radiance [lo, hi]",
        (1.0, 3.0),
        kind="range",
        ge=0.0,
        le=1e7,
    )
    color: tuple = _f("colour range", ((1.0, 1.0, 1.0), (1.0, 1.0, 1.0)), kind="rgb_range", ge=0.0, le=1.0)
    size: tuple = _f(
        "area light side [lo, hi], metres (area only)", (0.1, 0.3), kind="range", gt=0.0, le=100.0
    )


@dataclass
class LightingConfig:
    envmap: EnvmapConfig | None = _f(
        "the scene's one environment emitter (null: none)",
        EnvmapConfig(),
        kind="section",
        item=EnvmapConfig,
        nullable=True,
    )
    lights: list = _f("extra point / area lights", [], kind="sections", item=LightConfig)


@dataclass
class SensorConfig:
    preset: str = _f("polarisation camera model (polarimetry.sensor.CAMERA_PRESETS)", kind="str")
    overrides: dict = _f("CameraModel fields to override, e.g. {read_noise_e: 3.0}", {}, kind="dict")
    raw: bool = _f("also write raw/ sensor mosaics", True, kind="bool")


@dataclass
class RenderConfig:
    variant: str = _f(
        "Mitsuba variant (LLVM spectral polarised only)", "llvm_ad_spectral_polarized", kind="str"
    )
    spp: int = _f("samples per pixel", 64, kind="int", ge=1, le=1 << 16)
    max_depth: int = _f("path length limit (-1: unlimited)", 8, kind="int", ge=-1, le=1024)
    memory_limit_gb: float | None = _f(
        "render-buffer budget, GiB (null: the machine's physical RAM)",
        None,
        kind="float",
        nullable=True,
        gt=0.0,
    )


@dataclass
class SceneConfig:
    """A validated scene config. ``base_dir``: the folder relative mesh paths were resolved against."""

    objects: list = _f("annotated objects (at least one)", kind="sections", item=ObjectConfig)
    dataset: DatasetConfig = _f("name, seed and splits", DatasetConfig(), kind="section", item=DatasetConfig)
    distractors: DistractorConfig = _f(
        "non-annotated primitives", DistractorConfig(), kind="section", item=DistractorConfig
    )
    support: SupportConfig = _f("the table", SupportConfig(), kind="section", item=SupportConfig)
    background: BackgroundConfig = _f("walls", BackgroundConfig(), kind="section", item=BackgroundConfig)
    placement: PlacementConfig = _f(
        "object placement", PlacementConfig(), kind="section", item=PlacementConfig
    )
    camera: CameraConfig = _f("intrinsics and viewpoints", CameraConfig(), kind="section", item=CameraConfig)
    lighting: LightingConfig = _f(
        "environment map and lights", LightingConfig(), kind="section", item=LightingConfig
    )
    sensor: SensorConfig | None = _f(
        "polarisation sensor model (null: none, no raw/)",
        None,
        kind="section",
        item=SensorConfig,
        nullable=True,
    )
    render: RenderConfig = _f("Mitsuba settings", RenderConfig(), kind="section", item=RenderConfig)

    def resolved(self) -> dict:
        """JSON-able dict with every default filled and mesh paths absolute (load_config round-trips it)."""
        return _to_plain(self)

    def intrinsics(self) -> tuple[np.ndarray, int, int]:
        """(K (3, 3) float64, width, height) the frames are rendered with."""
        return camera_intrinsics(self.camera)

    def sensor_camera_dict(self) -> dict | None:
        """The ``polarimetry.sensor.CameraModel`` dict of the sensor section (preset + overrides), or None."""
        if self.sensor is None:
            return None
        from polarimetry.sensor import CAMERA_PRESETS as SENSORS

        return {**SENSORS[self.sensor.preset].to_dict(), **self.sensor.overrides}

    def with_seed(self, seed: int) -> SceneConfig:
        """The same config with another dataset seed (validated again)."""
        d = self.resolved()
        d["dataset"]["seed"] = seed
        return load_config(d)


# ------------------------------------------------------------------------------------ parsing


def _fail(path: str, msg: str):
    raise ConfigError(f"{path}: {msg}")


def _tname(v: Any) -> str:
    return "null" if v is None else type(v).__name__


def _num(v: Any, path: str, integer: bool = False) -> float | int:
    if isinstance(v, bool) or not isinstance(v, int | float):
        _fail(path, f"expected {'an integer' if integer else 'a number'}, got {_tname(v)} {v!r}")
    if integer and not isinstance(v, int):
        _fail(path, f"expected an integer, got {v!r}")
    if not math.isfinite(v):
        _fail(path, f"must be finite, got {v!r}")
    return int(v) if integer else float(v)


def _bounds(v: float, path: str, meta: dict) -> None:
    for key, ok, word in (
        ("ge", lambda a, b: a >= b, ">="),
        ("gt", lambda a, b: a > b, ">"),
        ("le", lambda a, b: a <= b, "<="),
        ("lt", lambda a, b: a < b, "<"),
    ):
        if meta.get(key) is not None and not ok(v, meta[key]):
            _fail(path, f"must be {word} {meta[key]}, got {v}")


def _list(v: Any, path: str, n: int | None = None) -> list:
    if not isinstance(v, list | tuple):
        _fail(path, f"expected a list, got {_tname(v)} {v!r}")
    if n is not None and len(v) != n:
        _fail(path, f"expected {n} values, got {len(v)}")
    return list(v)


def _choices(meta: dict) -> list:
    c = meta["choices"]
    return list(c() if callable(c) else c)


def _parse(v: Any, path: str, meta: dict, ctx: dict) -> Any:
    kind = meta["kind"]
    if v is None:
        if meta.get("nullable"):
            return None
        _fail(path, "must not be null")
    if kind in ("int", "float"):
        x = _num(v, path, kind == "int")
        _bounds(x, path, meta)
        return x
    if kind == "bool":
        if not isinstance(v, bool):
            _fail(path, f"expected true or false, got {_tname(v)} {v!r}")
        return v
    if kind == "str":
        if not isinstance(v, str):
            _fail(path, f"expected a string, got {_tname(v)} {v!r}")
        return v
    if kind == "choice":
        if not isinstance(v, str):
            _fail(path, f"expected a string, got {_tname(v)} {v!r}")
        if v not in _choices(meta):
            _fail(path, f"unknown {meta.get('what', 'value')} {v!r} (known: {', '.join(_choices(meta))})")
        return v
    if kind == "str_list":
        items = _list(v, path)
        if not items:
            _fail(path, "must not be empty")
        for i, s in enumerate(items):
            _parse(
                s,
                f"{path}[{i}]",
                {"kind": "choice", "choices": meta["choices"], "what": meta.get("what", "value")},
                ctx,
            )
        return list(items)
    if kind in ("range", "int_range"):
        integer = kind == "int_range"
        items = [v] * 2 if not isinstance(v, list | tuple) else _list(v, path, 2)
        lo, hi = (_num(x, path, integer) for x in items)
        if lo > hi:
            _fail(path, f"lo {lo} > hi {hi}")
        _bounds(lo, path, meta)
        _bounds(hi, path, meta)
        return (lo, hi)
    if kind in ("vec2", "size2"):
        items = _list(v, path, 2)
        out = tuple(_num(x, path, kind == "size2") for x in items)
        for x in out:
            _bounds(x, path, {**meta, "ge": 1} if kind == "size2" else meta)
        return out
    if kind == "rgb_range":
        items = _list(v, path)
        if len(items) == 3 and not any(isinstance(x, list | tuple) for x in items):
            items = [items, items]
        if len(items) != 2:
            _fail(path, "expected [r, g, b] or [[r, g, b], [r, g, b]]")
        lo, hi = (tuple(_num(x, path) for x in _list(c, path, 3)) for c in items)
        for a, b in zip(lo, hi):
            if a > b:
                _fail(path, f"lo {list(lo)} > hi {list(hi)} (per channel)")
            _bounds(a, path, meta)
            _bounds(b, path, meta)
        return (lo, hi)
    if kind == "matrix3":
        rows = _list(v, path, 3)
        return [[_num(x, path) for x in _list(r, path, 3)] for r in rows]
    if kind == "dict":
        if not isinstance(v, Mapping):
            _fail(path, f"expected a mapping, got {_tname(v)}")
        for k, x in v.items():
            if not isinstance(k, str):
                _fail(path, f"keys must be strings, got {k!r}")
            if not isinstance(x, str | int | float | bool):
                _fail(f"{path}.{k}", f"expected a scalar, got {_tname(x)}")
        return dict(v)
    if kind == "section":
        return _build(meta["item"], v, path, ctx)
    if kind == "sections":
        return [_build(meta["item"], x, f"{path}[{i}]", ctx) for i, x in enumerate(_list(v, path))]
    if kind == "split_map":
        if not isinstance(v, Mapping) or not v:
            _fail(path, "expected a non-empty mapping {split_name: {scenes, frames_per_scene}}")
        out = {}
        for k, x in v.items():
            if not isinstance(k, str) or not _SPLIT_NAME.match(k):
                _fail(f"{path}.{k}", "split names must match [a-z][a-z0-9_]*")
            out[k] = _build(SplitConfig, x, f"{path}.{k}", ctx)
        return out
    if kind == "sym_discrete":
        out = []
        for i, m in enumerate(_list(v, path)):
            vals = [_num(x, f"{path}[{i}]") for x in _list(m, f"{path}[{i}]", 16)]
            T = np.array(vals).reshape(4, 4)
            if not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4) or not np.allclose(
                T[3], [0, 0, 0, 1]
            ):
                _fail(f"{path}[{i}]", "not a rigid 4x4 transform (row-major, t in mm)")
            out.append(vals)
        return out
    if kind == "sym_continuous":
        out = []
        for i, s in enumerate(_list(v, path)):
            p = f"{path}[{i}]"
            if not isinstance(s, Mapping) or set(s) - {"axis", "offset"} or "axis" not in s:
                _fail(p, "expected {axis: [x, y, z], offset: [x, y, z] (mm)}")
            axis = [_num(x, f"{p}.axis") for x in _list(s["axis"], f"{p}.axis", 3)]
            if np.linalg.norm(axis) < 1e-9:
                _fail(f"{p}.axis", "must be non-zero")
            offset = [_num(x, f"{p}.offset") for x in _list(s.get("offset", [0, 0, 0]), f"{p}.offset", 3)]
            out.append({"axis": axis, "offset": offset})
        return out
    raise AssertionError(f"unknown kind {kind}")  # pragma: no cover


def _build(cls: type, data: Any, path: str, ctx: dict):
    if dataclasses.is_dataclass(data) and not isinstance(data, type):
        data = _to_plain(data)
    if not isinstance(data, Mapping):
        _fail(path, f"expected a mapping, got {_tname(data)} {data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    prefix = f"{path}." if path else ""
    for k in data:
        if k not in fields:
            _fail(f"{prefix}{k}", f"unknown key (known: {', '.join(fields)})")
    kw = {}
    for name, f in fields.items():
        if name in data:
            kw[name] = _parse(data[name], f"{prefix}{name}", dict(f.metadata), ctx)
        elif f.default is MISSING and f.default_factory is MISSING:
            _fail(f"{prefix}{name}", "required key is missing")
        elif f.metadata["kind"] in ("section", "sections") and f.default_factory is not MISSING:
            # default sections go through the same checks (their defaults get filled too)
            kw[name] = _parse(_to_plain(f.default_factory()), f"{prefix}{name}", dict(f.metadata), ctx)
    obj = cls(**kw)
    check = _CHECKS.get(cls)
    if check is not None:
        check(obj, path, ctx)
    return obj


def _to_plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {k: _to_plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_to_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


# ------------------------------------------------------------------------------ cross checks


def _builtin_defs() -> dict:
    from .assets import BUILTIN_OBJECTS

    return BUILTIN_OBJECTS


def _check_material(m: MaterialConfig, path: str, ctx: dict) -> None:
    try:
        r = resolve_material(m, path)  # warns for an allowed depolarising material
    except MaterialError as e:
        raise ConfigError(str(e)) from None
    # fill the preset's defaults so resolved() shows the ranges actually drawn from
    if r.roughness is not None:
        m.roughness = r.roughness
    if r.ior is not None:
        m.ior = r.ior
    if r.conductor is not None:
        m.conductor = r.conductor
    if r.color_rgb is not None or r.color_hsv is not None:
        m.color = ColorConfig(rgb=r.color_rgb, hsv=r.color_hsv)


def _check_color(c: ColorConfig, path: str, ctx: dict) -> None:
    if (c.rgb is None) == (c.hsv is None):
        _fail(path, "give exactly one of 'rgb' or 'hsv'")
    if c.hsv is not None and any(x > 1.0 for x in (*c.hsv[0][1:], *c.hsv[1][1:])):
        _fail(f"{path}.hsv", "saturation and value must be <= 1")


def _check_object(o: ObjectConfig, path: str, ctx: dict) -> None:
    if o.mesh is None:
        builtins = _builtin_defs()
        if o.name is None:
            _fail(path, "give 'name' (a built-in object) or 'mesh' (a mesh file)")
        if o.name not in builtins:
            _fail(f"{path}.name", f"unknown built-in object {o.name!r} (known: {', '.join(builtins)})")
        if o.unit != "mm":
            _fail(f"{path}.unit", "only valid together with 'mesh' (built-ins are in mm)")
        d = builtins[o.name]
        if o.material is None:
            o.material = MaterialConfig(d.default_material)
            _check_material(o.material, f"{path}.material", ctx)
        if o.prior_eta is None:
            o.prior_eta = float(d.prior_eta)
        if o.transparent is None:
            o.transparent = bool(d.transparent)
    else:
        p = Path(os.path.expanduser(o.mesh))
        p = p if p.is_absolute() else Path(ctx["base_dir"]) / p
        o.mesh = str(p.resolve())
        _check_mesh(o.mesh, o.unit, f"{path}.mesh")
        if o.name is None:
            o.name = p.stem
        if o.material is None:
            _fail(f"{path}.material", "required for mesh objects")
        if o.prior_eta is None:
            _fail(f"{path}.prior_eta", "required for mesh objects (the refractive index the priors assume)")
        if o.transparent is None:
            o.transparent = MATERIAL_PRESETS[o.material.preset].family in ("dielectric", "thindielectric")


def _check_mesh(mesh: str, unit: str, path: str) -> None:
    from .assets import load_mesh_file

    if not Path(mesh).is_file():
        _fail(path, f"mesh file not found: {mesh}")
    try:
        m = load_mesh_file(mesh, unit)
    except Exception as e:  # B's loader: missing / unreadable / empty / non-finite
        _fail(path, str(e) if mesh in str(e) else f"{mesh}: {e}")
    v = np.asarray(m.vertices)
    if v.size == 0 or len(m.faces) == 0:
        _fail(path, f"{mesh}: mesh has no triangles")
    if not np.all(np.isfinite(v)):
        _fail(path, f"{mesh}: non-finite vertex coordinates")


def _check_camera(c: CameraConfig, path: str, ctx: dict) -> None:
    explicit = c.K is not None or c.resolution is not None
    if explicit and "preset" in ctx["raw_keys"](path) and c.preset is not None:
        _fail(f"{path}.preset", "give either 'preset' or 'K' + 'resolution', not both")
    if explicit:
        c.preset = None
        if c.K is None or c.resolution is None:
            _fail(f"{path}.K" if c.K is None else f"{path}.resolution", "'K' and 'resolution' go together")
        problem = intrinsics_problem(np.array(c.K), *c.resolution)
        if problem:
            _fail(f"{path}.K", problem)
    elif c.preset is None:
        _fail(f"{path}.preset", "give a preset or K + resolution")


def _check_envmap(e: EnvmapConfig, path: str, ctx: dict) -> None:
    He, We = e.resolution
    if He < 4 or We < 8:
        _fail(f"{path}.resolution", f"need at least [4, 8], got {list(e.resolution)}")
    px_deg = 180.0 / (He - 1)
    if e.blobs.count[1] > 0 and e.blobs.radius[0] < px_deg:
        _fail(f"{path}.blobs.radius", f"must be >= one envmap pixel ({px_deg:.2f} deg at height {He})")


def _check_presets(section: Any, path: str, ctx: dict) -> None:
    for i, name in enumerate(section.materials):
        try:
            resolve_material({"preset": name}, f"{path}.materials[{i}]")
        except MaterialError as e:
            raise ConfigError(str(e)) from None


def _check_sensor(s: SensorConfig, path: str, ctx: dict) -> None:
    try:
        from polarimetry.sensor import CAMERA_PRESETS as SENSORS
        from polarimetry.sensor import CameraModel
    except ImportError:  # pragma: no cover - helper A's module missing
        SENSORS, CameraModel = dict.fromkeys(SENSOR_PRESETS_FALLBACK), None
    if s.preset not in SENSORS:
        _fail(f"{path}.preset", f"unknown sensor preset {s.preset!r} (known: {', '.join(SENSORS)})")
    if CameraModel is None:
        return
    names = [f.name for f in dataclasses.fields(CameraModel)]
    for k in s.overrides:
        if k not in names:
            _fail(f"{path}.overrides.{k}", f"unknown CameraModel field (known: {', '.join(names)})")
    try:
        CameraModel.from_dict({**SENSORS[s.preset].to_dict(), **s.overrides})
    except (TypeError, ValueError) as e:
        msg = str(e)
        m = re.match(r"CameraModel\.(\w+): (.*)", msg)
        _fail(f"{path}.overrides.{m.group(1)}" if m else f"{path}.overrides", m.group(2) if m else msg)


def _check_render(r: RenderConfig, path: str, ctx: dict) -> None:
    if not (r.variant.startswith("llvm_") and r.variant.endswith("spectral_polarized")):
        _fail(
            f"{path}.variant",
            f"only LLVM spectral polarised variants are allowed (llvm_ad_spectral_polarized), "
            f"got {r.variant!r}",
        )
    if r.max_depth == 0:
        _fail(f"{path}.max_depth", "must be >= 1 or -1 (unlimited)")


def _check_scene(cfg: SceneConfig, path: str, ctx: dict) -> None:
    if not cfg.objects:
        _fail("objects", "need at least one object")
    seen: dict[int, int] = {}
    for i, o in enumerate(cfg.objects):
        if o.obj_id in seen:
            _fail(f"objects[{i}].obj_id", f"duplicate obj_id {o.obj_id} (also objects[{seen[o.obj_id]}])")
        seen[o.obj_id] = i
    if sum(o.count[1] for o in cfg.objects) < 1:
        _fail("objects", "every object has count hi = 0: nothing to annotate")
    if cfg.support.enabled and any(a > s for a, s in zip(cfg.placement.area, cfg.support.size)):
        _fail(
            "placement.area",
            f"{list(cfg.placement.area)} is larger than support.size {list(cfg.support.size)}",
        )
    K, W, H = camera_intrinsics(cfg.camera)
    need = W * H * cfg.render.spp * RENDER_CHANNELS * RENDER_BYTES_PER_VALUE
    limit = (cfg.render.memory_limit_gb or physical_ram_bytes() / 2**30) * 2**30
    if need > limit:
        _fail(
            "camera.resolution",
            f"{W}x{H} at {cfg.render.spp} spp needs ~{need / 2**30:.1f} GiB of render "
            f"buffers (W*H*spp*{RENDER_CHANNELS} channels*{RENDER_BYTES_PER_VALUE} B), more "
            f"than the {limit / 2**30:.1f} GiB available; lower the resolution or render.spp",
        )
    if cfg.sensor is not None:
        try:
            from polarimetry.sensor import CAMERA_PRESETS as SENSORS

            block = SENSORS[cfg.sensor.preset].mosaic_pattern.block
        except (ImportError, AttributeError, KeyError):  # pragma: no cover
            block = 2
        if W % block or H % block:
            _fail(
                "camera.resolution",
                f"{W}x{H}: width and height must be multiples of {block} for the "
                f"{cfg.sensor.preset} mosaic (sensor.preset)",
            )


_CHECKS: dict[type, Callable] = {
    MaterialConfig: _check_material,
    ColorConfig: _check_color,
    ObjectConfig: _check_object,
    CameraConfig: _check_camera,
    EnvmapConfig: _check_envmap,
    DistractorConfig: _check_presets,
    BackgroundConfig: _check_presets,
    SensorConfig: _check_sensor,
    RenderConfig: _check_render,
    SceneConfig: _check_scene,
}


def physical_ram_bytes() -> int:
    """Total physical memory of this machine (os.sysconf)."""
    return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))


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


# ---------------------------------------------------------------------------------- public API


def read_yaml(path: str | Path) -> Any:
    """Parse a YAML file (safe types only; a repeated key is an error, not a silent overwrite).

    Every problem is a one-line ``ConfigError``: ``FILE: config file not found``, ``FILE: not a
    UTF-8 text file``, or ``FILE:LINE:COL: not valid YAML: ...`` (1-based, from PyYAML's mark).
    """
    import yaml

    class UniqueKeyLoader(yaml.SafeLoader):
        def construct_mapping(self, node, deep=False):
            seen: set = set()
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=True)
                if isinstance(key, str | int | float | bool) and key in seen:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"duplicate key {key!r}", key_node.start_mark
                    )
                seen.add(key)
            return super().construct_mapping(node, deep=deep)

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: config file not found")
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{p}: not a UTF-8 text file (byte {e.start})") from None
    except OSError as e:
        raise ConfigError(f"{p}: cannot read the config ({e.strerror or e})") from None
    try:
        return yaml.load(text, Loader=UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        what = e.problem or e.context or "syntax error"
        if e.problem and e.context:
            what += f" ({e.context})"
        loc = f"{p}:{mark.line + 1}:{mark.column + 1}" if mark is not None else str(p)
        raise ConfigError(f"{loc}: not valid YAML: {what}") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{p}: not valid YAML: {' '.join(str(e).split())}") from None


def load_config(source: str | Path | Mapping, base_dir: str | Path | None = None) -> SceneConfig:
    """A YAML file (``yaml.safe_load``) or a dict -> validated ``SceneConfig``.

    Relative mesh paths resolve against the YAML file's folder (``base_dir`` or the current folder
    for dicts). Raises ``ConfigError`` (message starts with the key path) for any problem, and for
    a missing / unreadable config file.
    """
    if isinstance(source, Mapping):
        data = copy.deepcopy(dict(source))
        base = Path(base_dir) if base_dir is not None else Path.cwd()
        where = "<root>"
    else:
        p = Path(source)
        data = read_yaml(p)
        base = Path(base_dir) if base_dir is not None else p.parent
        if data is None:
            raise ConfigError(f"{p}: empty config")
        where = str(p)
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping at the top level, got {_tname(data)}")

    def raw_keys(path: str) -> set:
        node: Any = data
        for part in re.findall(r"[^.\[\]]+|\[\d+\]", path):
            if part.startswith("["):
                node = node[int(part[1:-1])]
            else:
                node = node.get(part, {}) if isinstance(node, Mapping) else {}
        return set(node) if isinstance(node, Mapping) else set()

    return _build(SceneConfig, data, "", {"base_dir": base.resolve(), "raw_keys": raw_keys})


def config_hash(cfg: SceneConfig) -> str:
    """sha256 of the canonical (sorted-keys, compact) JSON of ``cfg.resolved()``."""
    blob = json.dumps(cfg.resolved(), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(blob.encode()).hexdigest()


def schema_fields(cls: type = SceneConfig, prefix: str = "") -> list[tuple[str, str, str, str]]:
    """Every key of the schema: (key path, kind, default as JSON, doc); list items as ``key[]``."""
    rows = []
    for f in dataclasses.fields(cls):
        md = f.metadata
        key = f"{prefix}{f.name}"
        if f.default is not MISSING:
            default = f.default
        elif f.default_factory is not MISSING:
            default = f.default_factory()
        else:
            default = "required"
        dflt = default if default == "required" else json.dumps(_to_plain(default))
        if md["kind"] in ("section", "sections"):
            dflt = "required" if default == "required" else ("null" if default is None else "(section)")
        rows.append((key, md["kind"] + (" or null" if md.get("nullable") else ""), dflt, _doc_bounds(md)))
        if md["kind"] == "section":
            rows += schema_fields(md["item"], f"{key}.")
        elif md["kind"] == "sections":
            rows += schema_fields(md["item"], f"{key}[].")
        elif md["kind"] == "split_map":
            rows += schema_fields(SplitConfig, f"{key}.<split>.")
    return rows


def _doc_bounds(md: Mapping) -> str:
    parts = [md["doc"]]
    if md["kind"] in ("choice", "str_list") and not callable(md.get("choices")):
        parts.append(f"(one of: {', '.join(md['choices'])})")
    b = [
        f"{w} {md[k]}"
        for k, w in (("ge", ">="), ("gt", ">"), ("le", "<="), ("lt", "<"))
        if md.get(k) is not None
    ]
    if b:
        parts.append(f"({', '.join(b)})")
    return " ".join(parts)


def schema_markdown() -> str:
    """The key reference as a Markdown table (scenes/README.md embeds it)."""
    lines = ["| key | type | default | meaning |", "|---|---|---|---|"]
    for key, kind, dflt, doc in schema_fields():
        lines.append(f"| `{key}` | {kind} | `{dflt}` | {doc.replace('|', '/')} |")
    return "\n".join(lines) + "\n"
