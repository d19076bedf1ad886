"""Material presets and their randomisation -> polarisation-aware Mitsuba BSDF dicts.

A preset names a BSDF family and default randomisation ranges; a material config (``MaterialConfig``
in ``config.py``, or the same keys as a plain dict) picks a preset and may narrow or widen its ranges.
``material_bsdf`` draws one material from an explicit generator.

Which Mitsuba BSDFs keep polarisation (measured, see the team's Mitsuba notes): ``conductor``,
``roughconductor``, smooth ``dielectric`` and ``pplastic``. ``diffuse``, ``plastic``, ``roughplastic``,
``principled``, ``roughdielectric`` and ``thindielectric`` depolarise *silently*: a dataset built with
them has wrong polarisation. A material that resolves to one of those is refused unless its config
sets ``allow_depolarising: true``.

Roughness is the GGX ``alpha`` everywhere (0 = perfectly smooth). A conductor with roughness range
[0, 0] renders as ``conductor``, anything rougher as ``roughconductor``; a dielectric likewise as
``dielectric`` / ``roughdielectric`` (the latter depolarises). Conductors and ``pplastic`` are one-sided
in Mitsuba, so they are wrapped in ``twosided`` (open or thin meshes would otherwise show black backs).
"""

from __future__ import annotations

import colorsys
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from polar6d.errors import Polar6dError

Range = tuple[float, float]
RGB = tuple[float, float, float]

# BSDF families a preset can name, and the Mitsuba types they resolve to
FAMILIES = ("conductor", "dielectric", "pplastic", "diffuse", "thindielectric")
POLARISING_TYPES = frozenset({"conductor", "roughconductor", "dielectric", "pplastic"})
DEPOLARISING_TYPES = frozenset(
    {"diffuse", "plastic", "roughplastic", "principled", "roughdielectric", "thindielectric"}
)
# Spectral conductor presets Mitsuba 3.9.1 accepts for ``material`` (checked by loading each one in
# tests/datagen/test_materials.py). There is no iron: steel uses chromium, whose n, k at 550 nm
# (3.2 + 3.3i) are close to stainless steel's (about 2.8 + 3.7i).
MITSUBA_CONDUCTORS = (
    "a-C",
    "Ag",
    "Al",
    "AlAs",
    "AlSb",
    "Au",
    "Be",
    "Cr",
    "Cu",
    "Cu2O",
    "CuO",
    "Hg",
    "HgTe",
    "Ir",
    "K",
    "Li",
    "MgO",
    "Mo",
    "Na_palik",
    "Nb",
    "Ni_palik",
    "Rh",
    "Se",
    "SiC",
    "Ta",
    "Te",
    "TiC",
    "TiN",
    "TiO2",
    "VC",
    "V_palik",
    "VN",
    "W",
    "none",
)
# pplastic is singular at alpha = 0 (a delta lobe it does not model); keep a floor
PPLASTIC_MIN_ROUGHNESS = 0.005
ROUGHNESS_MAX = 1.0
IOR_BOUNDS = (1.0, 4.0)


@dataclass(frozen=True)
class MaterialPreset:
    """A named material: BSDF family + default randomisation ranges (ranges are [lo, hi], uniform).

    ``color_rgb`` / ``color_hsv`` (hue in degrees, saturation and value in [0, 1]) give the diffuse
    reflectance of ``pplastic`` / ``diffuse``; at most one of them is set.
    """

    family: str
    doc: str
    conductor: str | None = None
    roughness: Range = (0.0, 0.0)
    ior: Range | None = None
    color_rgb: tuple[RGB, RGB] | None = None
    color_hsv: tuple[RGB, RGB] | None = None


def _grey(lo: float, hi: float) -> tuple[RGB, RGB]:
    return ((lo, lo, lo), (hi, hi, hi))


def _pplastic(
    doc: str,
    roughness: Range,
    ior: Range,
    *,
    rgb: tuple[RGB, RGB] | None = None,
    hsv: tuple[RGB, RGB] | None = None,
) -> MaterialPreset:
    """A polarised plastic preset: GGX roughness and coat IOR ranges, base colour as RGB or HSV range."""
    return MaterialPreset("pplastic", doc, roughness=roughness, ior=ior, color_rgb=rgb, color_hsv=hsv)


MATERIAL_PRESETS: dict[str, MaterialPreset] = {
    # conductors (complex IOR from Mitsuba's spectral tables)
    "polished_aluminium": MaterialPreset("conductor", "polished aluminium (drink can)", "Al", (0.01, 0.04)),
    "brushed_aluminium": MaterialPreset("conductor", "brushed / bead-blasted aluminium", "Al", (0.12, 0.25)),
    "chrome": MaterialPreset("conductor", "chrome plating: a perfect chromium mirror", "Cr", (0.0, 0.0)),
    "steel": MaterialPreset("conductor", "stainless steel cutlery (chromium optics)", "Cr", (0.03, 0.10)),
    "gold": MaterialPreset("conductor", "polished gold", "Au", (0.01, 0.06)),
    "copper": MaterialPreset("conductor", "slightly tarnished copper", "Cu", (0.03, 0.10)),
    "silver": MaterialPreset("conductor", "polished silver", "Ag", (0.01, 0.05)),
    # dielectrics
    "glass": MaterialPreset("dielectric", "clear smooth glass (bottle)", ior=(1.50, 1.53)),
    "frosted_glass": MaterialPreset(
        "dielectric", "rough glass: roughdielectric, DEPOLARISING", roughness=(0.05, 0.2), ior=(1.5, 1.5)
    ),
    "thin_glass": MaterialPreset("thindielectric", "thin glass sheet: DEPOLARISING", ior=(1.5, 1.5)),
    # polarised plastics (specular dielectric coat over a diffuse base)
    "ceramic": _pplastic("white glazed ceramic (cup)", (0.02, 0.06), (1.5, 1.5), rgb=_grey(0.8, 0.92)),
    "ceramic_glazed": _pplastic(
        "coloured glossy glaze (teapot)",
        (0.01, 0.04),
        (1.52, 1.56),
        hsv=((0.0, 0.2, 0.35), (360.0, 0.8, 0.9)),
    ),
    "plastic_matte": _pplastic(
        "matte coloured plastic", (0.25, 0.45), (1.45, 1.55), hsv=((0.0, 0.2, 0.2), (360.0, 0.9, 0.9))
    ),
    "plastic_glossy": _pplastic(
        "glossy coloured plastic", (0.02, 0.08), (1.45, 1.55), hsv=((0.0, 0.2, 0.2), (360.0, 0.9, 0.9))
    ),
    "black_plastic": _pplastic("glossy black plastic", (0.03, 0.10), (1.49, 1.49), rgb=_grey(0.01, 0.04)),
    "textureless_white": _pplastic(
        "uniform white, semi-gloss", (0.1, 0.2), (1.5, 1.5), rgb=_grey(0.85, 0.85)
    ),
    "textureless_grey": _pplastic(
        "uniform mid grey, semi-gloss", (0.1, 0.2), (1.5, 1.5), rgb=_grey(0.4, 0.4)
    ),
    "textureless_black": _pplastic(
        "uniform black, semi-gloss", (0.1, 0.2), (1.5, 1.5), rgb=_grey(0.03, 0.03)
    ),
    # supports and backgrounds
    "wood": _pplastic(
        "varnished wood (table tops)", (0.15, 0.35), (1.5, 1.5), hsv=((20.0, 0.4, 0.25), (40.0, 0.7, 0.6))
    ),
    "paper_white": _pplastic("white paper / painted wall", (0.4, 0.6), (1.5, 1.5), rgb=_grey(0.7, 0.85)),
    "lambertian": MaterialPreset("diffuse", "ideal diffuse: DEPOLARISING", color_rgb=_grey(0.5, 0.5)),
}

_COLOR_FAMILIES = ("pplastic", "diffuse")
_IOR_FAMILIES = ("dielectric", "pplastic", "thindielectric")
_ROUGH_FAMILIES = ("conductor", "dielectric", "pplastic")


class MaterialError(Polar6dError):
    """A material config that cannot be built; ``key_path`` names the offending key (the message
    starts with it)."""


def _key(path: str, key: str) -> str:
    """``path.key``, or ``key`` alone below an empty path (validation relative to a section)."""
    return f"{path}.{key}" if path else key


@dataclass(frozen=True)
class ResolvedMaterial:
    """A preset with the config's overrides applied: every range explicit."""

    preset: str
    family: str
    conductor: str | None
    roughness: Range | None
    ior: Range | None
    color_rgb: tuple[RGB, RGB] | None
    color_hsv: tuple[RGB, RGB] | None
    allow_depolarising: bool

    @property
    def mitsuba_type(self) -> str:
        """The Mitsuba BSDF type this material renders as (before the ``twosided`` wrapper)."""
        rough = self.roughness is not None and self.roughness[1] > 0
        if self.family == "conductor":
            return "roughconductor" if rough else "conductor"
        if self.family == "dielectric":
            return "roughdielectric" if rough else "dielectric"
        return self.family

    @property
    def polarising(self) -> bool:
        return self.mitsuba_type in POLARISING_TYPES


def _get(cfg: Any, key: str, default=None):
    if isinstance(cfg, Mapping):
        return cfg.get(key, default)
    return getattr(cfg, key, default)


def _pair(x: Any) -> tuple:
    if x is None:
        return None
    if isinstance(x, int | float):
        return (float(x), float(x))
    return tuple(tuple(float(c) for c in v) if isinstance(v, list | tuple) else float(v) for v in x)


def resolve_material(cfg: Any, path: str = "material") -> ResolvedMaterial:
    """Preset + overrides -> ``ResolvedMaterial``; ``MaterialError`` (key path below ``path``; with
    ``path=""`` the key paths are relative to the material, as the config schema's checks use them).

    ``cfg`` is a ``MaterialConfig`` or a dict with keys ``preset`` and optional ``roughness``, ``ior``,
    ``color`` ({``rgb``: [[r,g,b],[r,g,b]]} or {``hsv``: [[h,s,v],[h,s,v]]}), ``conductor``,
    ``allow_depolarising``. A depolarising result without ``allow_depolarising`` is an error; with it,
    a ``UserWarning`` is emitted.
    """
    name = _get(cfg, "preset")
    if name not in MATERIAL_PRESETS:
        raise MaterialError(
            f"unknown preset {name!r} (known: {', '.join(MATERIAL_PRESETS)})", _key(path, "preset")
        )
    p = MATERIAL_PRESETS[name]
    fam = p.family
    roughness = _pair(_get(cfg, "roughness")) or (p.roughness if fam in _ROUGH_FAMILIES else None)
    ior = _pair(_get(cfg, "ior")) or p.ior
    conductor = _get(cfg, "conductor") or p.conductor
    color = _get(cfg, "color")
    rgb, hsv = p.color_rgb, p.color_hsv
    if color is not None:
        rgb, hsv = _pair(_get(color, "rgb")), _pair(_get(color, "hsv"))
        if isinstance(color, Mapping):  # plain dicts: a single [r, g, b] means a fixed colour
            rgb = (rgb, rgb) if rgb is not None and not isinstance(rgb[0], tuple) else rgb
            hsv = (hsv, hsv) if hsv is not None and not isinstance(hsv[0], tuple) else hsv
        if (rgb is None) == (hsv is None):
            raise MaterialError("give exactly one of 'rgb' or 'hsv'", _key(path, "color"))
    for key, given, allowed in (
        ("roughness", _get(cfg, "roughness"), _ROUGH_FAMILIES),
        ("ior", _get(cfg, "ior"), _IOR_FAMILIES),
        ("color", color, _COLOR_FAMILIES),
        ("conductor", _get(cfg, "conductor"), ("conductor",)),
    ):
        if given is not None and fam not in allowed:
            raise MaterialError(f"not used by preset {name!r} (a {fam} material)", _key(path, key))
    if conductor is not None and conductor not in MITSUBA_CONDUCTORS:
        raise MaterialError(
            f"unknown Mitsuba conductor {conductor!r} (known: {', '.join(MITSUBA_CONDUCTORS)})",
            _key(path, "conductor"),
        )
    if roughness is not None:
        if not 0.0 <= roughness[0] <= roughness[1] <= ROUGHNESS_MAX:
            raise MaterialError(
                f"need 0 <= lo <= hi <= {ROUGHNESS_MAX}, got {list(roughness)}", _key(path, "roughness")
            )
        if fam == "pplastic" and roughness[0] < PPLASTIC_MIN_ROUGHNESS:
            raise MaterialError(
                f"pplastic needs roughness >= {PPLASTIC_MIN_ROUGHNESS}, got {list(roughness)}",
                _key(path, "roughness"),
            )
    if ior is not None and not IOR_BOUNDS[0] <= ior[0] <= ior[1] <= IOR_BOUNDS[1]:
        raise MaterialError(
            f"need {IOR_BOUNDS[0]} <= lo <= hi <= {IOR_BOUNDS[1]}, got {list(ior)}", _key(path, "ior")
        )
    for key, c, hi in (("color.rgb", rgb, (1, 1, 1)), ("color.hsv", hsv, (360, 1, 1))):
        if c is not None and not all(0 <= lo <= h <= m for lo, h, m in zip(c[0], c[1], hi)):
            raise MaterialError(f"need 0 <= lo <= hi <= {list(hi)} per channel, got {c}", _key(path, key))
    r = ResolvedMaterial(
        name, fam, conductor, roughness, ior, rgb, hsv, bool(_get(cfg, "allow_depolarising", False))
    )
    if not r.polarising:
        msg = (
            f"preset {name!r} renders as Mitsuba '{r.mitsuba_type}', which depolarises light "
            "silently (the polarisation of these pixels will be wrong)"
        )
        if not r.allow_depolarising:
            raise MaterialError(msg + "; set allow_depolarising: true to use it anyway", path or None)
        warnings.warn(f"{path}: {msg}" if path else msg, UserWarning, stacklevel=2)
    return r


def _uniform(rng: np.random.Generator, r: Range) -> float:
    lo, hi = r
    return float(lo) if lo == hi else float(rng.uniform(lo, hi))


def _draw_color(m: ResolvedMaterial, rng: np.random.Generator) -> list[float]:
    if m.color_rgb is not None:
        return [_uniform(rng, (lo, hi)) for lo, hi in zip(*m.color_rgb)]
    h, s, v = (_uniform(rng, (lo, hi)) for lo, hi in zip(*m.color_hsv))
    return [float(c) for c in colorsys.hsv_to_rgb((h % 360.0) / 360.0, s, v)]


def _rgb(value: list[float]) -> dict:
    return {"type": "rgb", "value": [float(c) for c in value]}


def material_info(material_cfg: Any, path: str = "material") -> dict:
    """The material's distribution as JSON for ``models/objects.json`` (ranges, not draws).

    ``{"type": <Mitsuba type>, "preset", "polarising", "conductor"?, "roughness"? [lo, hi],
    "ior"? [lo, hi], "color_rgb"? / "color_hsv"? [[..], [..]]}``.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # already warned when the config was loaded
        m = resolve_material(material_cfg, path)
    d: dict[str, Any] = {"type": m.mitsuba_type, "preset": m.preset, "polarising": m.polarising}
    for key in ("conductor", "roughness", "ior", "color_rgb", "color_hsv"):
        v = getattr(m, key)
        if v is not None:
            d[key] = v if isinstance(v, str) else [list(x) if isinstance(x, tuple) else x for x in v]
    return d


def material_bsdf(material_cfg: Any, rng: np.random.Generator, path: str = "material") -> tuple[dict, dict]:
    """Draw one material: (Mitsuba BSDF dict, JSON dict of the drawn parameters).

    The JSON dict is ``{"type", "preset", "polarising", "conductor"? (Mitsuba spectral name),
    "roughness"? (GGX alpha), "ior"?, "color"? (linear RGB reflectance)}`` — the values this draw
    rendered with (``material_info`` gives the distribution for ``models/objects.json``).
    Draw order is fixed (roughness, ior, colour) so a seed reproduces the same material.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = resolve_material(material_cfg, path)
    t = m.mitsuba_type
    info: dict[str, Any] = {"type": t, "preset": m.preset, "polarising": m.polarising}
    alpha = _uniform(rng, m.roughness) if m.roughness is not None else None
    ior = _uniform(rng, m.ior) if m.ior is not None else None
    color = _draw_color(m, rng) if (m.color_rgb or m.color_hsv) else None
    bsdf: dict[str, Any] = {"type": t}
    if m.family == "conductor":
        bsdf["material"] = m.conductor
        info["conductor"] = m.conductor
        if t == "roughconductor":
            bsdf.update(distribution="ggx", alpha=alpha)
            info["roughness"] = alpha
        bsdf = {"type": "twosided", "bsdf": bsdf}
    elif m.family in ("dielectric", "thindielectric"):
        bsdf.update(int_ior=ior, ext_ior=1.000277)  # air
        info["ior"] = ior
        if t == "roughdielectric":
            bsdf.update(distribution="ggx", alpha=alpha)
            info["roughness"] = alpha
    elif m.family == "pplastic":
        bsdf.update(diffuse_reflectance=_rgb(color), alpha=alpha, int_ior=ior, ext_ior=1.000277)
        info.update(roughness=alpha, ior=ior, color=color)
        bsdf = {"type": "twosided", "bsdf": bsdf}
    elif m.family == "diffuse":
        bsdf["reflectance"] = _rgb(color)
        info["color"] = color
        bsdf = {"type": "twosided", "bsdf": bsdf}
    else:  # pragma: no cover - FAMILIES is closed
        raise MaterialError(f"unsupported family {m.family!r}", _key(path, "preset"))
    return bsdf, info
