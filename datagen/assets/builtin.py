"""The seed paper's six objects, built procedurally (nothing downloaded), in millimetres.

Object frames: bodies of revolution (cup, teapot, can, bottle) stand on their base with +z up the
axis; flat cutlery (fork, knife) lies with its length along +x (handle at -x) and its faces
normal to z. Every mesh is then shifted so its bounding-box centre is the origin (BOP style).

Modelling choices (they decide the symmetries, which are declared honestly, BOP style: proper
rotations only, mirror symmetries are not listed):

- cup: ceramic mug Ø80 x 95 mm, 4 mm wall, open cavity, C-handle. The handle breaks the
  rotational symmetry: no symmetry.
- teapot: solid glazed body of revolution with lid seam, domed lid and knob, a swept spout with a
  blind bore and a C-handle (about 205 mm from spout tip to handle). The interior is not
  modelled (opaque glaze).
  No symmetry.
- can: 330/355 ml drink can Ø66 x 122 mm with domed base, standing ring, necked shoulder, seam
  bead and recessed lid panel, as a closed solid. The **pull tab is not modelled**: it is a few
  millimetres high, hard to see in the paper's images, and without it the can is a body of
  revolution, so its continuous symmetry about z is exact. Continuous symmetry about z.
- bottle: glass bottle Ø70 x 250 mm modelled as a thick-walled vessel (outer and inner surface,
  3 mm walls, 3.5 mm neck, thick punted base; the cavity is open at the mouth), i.e. one closed
  genus-0 glass solid, as a smooth dielectric render needs. Continuous symmetry about z.
- fork: 190 mm, four tines, 3.2 mm thick handle, bent profile (raised head and butt). The only
  symmetry is the mirror y -> -y, not a proper rotation: no symmetry.
- knife: 210 mm table knife: rounded handle, bolster, wedge blade (spine 2.2 mm, edge 0.35 mm)
  with a rounded tip. Spine and edge differ, so no 180° rotation maps it onto itself; the
  mirror z -> -z is not a proper rotation: no symmetry.

Vertex normals are split where the dihedral angle exceeds ``geometry.DEFAULT_CREASE_DEG``
(rims, foot rings, blade edge, tine sides, handle joints), smooth elsewhere.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache

import numpy as np
import trimesh
from scipy.interpolate import CubicSpline, PchipInterpolator

from datagen.assets import geometry as g
from datagen.assets.model import ObjectModel

Z_AXIS_SYMMETRY = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
SEGMENTS = 96  # facets around bodies of revolution (chord sag at r = 35 mm: 0.019 mm)


@dataclass(frozen=True)
class ObjectDef:
    """A built-in object: how to build its geometry and what the generator should assume about it."""

    name: str
    build: Callable[[], tuple[np.ndarray, np.ndarray]]  # -> closed solid (V mm, F) before finalize
    prior_eta: float
    transparent: bool
    default_material: str
    symmetries: dict = field(default_factory=dict)
    description: str = ""


# ----------------------------------------------------------------------------------- helpers


def _spline(points: np.ndarray, count: int) -> np.ndarray:
    """Smooth curve through control points (chord-length cubic spline), ``count`` samples."""
    p = np.asarray(points, np.float64)
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    cs = CubicSpline(s, p, bc_type="natural")
    return g.resample_by_length(cs(np.linspace(0, s[-1], 8 * count)), count)


def _smoothstep(t):
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _flat_rings(x, y_top, y_bot, t_top, t_bot, exponent, m, z_off=None):
    """Rings of flat cutlery: section across y from y_bot to y_top, thickness tapering linearly
    from t_bot (at y_bot) to t_top (at y_top), superellipse-rounded edges.

    Shape: all station arrays (S,) -> rings (S, m, 3).
    """
    u = 2 * np.pi * np.arange(m) / m
    c, s = np.cos(u), np.sin(u)
    e = np.asarray(exponent, np.float64)[:, None]
    ys = np.sign(c) * np.abs(c) ** (2 / e)
    zs = np.sign(s) * np.abs(s) ** (2 / e)
    a = (np.asarray(y_top) - np.asarray(y_bot))[:, None] / 2
    yc = (np.asarray(y_top) + np.asarray(y_bot))[:, None] / 2
    half_t = 0.5 * (
        np.asarray(t_bot)[:, None] + (np.asarray(t_top) - np.asarray(t_bot))[:, None] * (ys + 1) / 2
    )
    z = half_t * zs + (0 if z_off is None else np.asarray(z_off)[:, None])
    X = np.broadcast_to(np.asarray(x, np.float64)[:, None], ys.shape)
    return np.stack([X, yc + a * ys, z], axis=-1)


def _round_end(x0: float, length: float, n: int, at_start: bool):
    """Stations and shrink factors of an elliptic rounded end (factor 1 at the body, -> 0 at the apex)."""
    t = np.linspace(0.12, np.pi / 2, n) if at_start else np.linspace(np.pi / 2, 0.12, n)
    xs = x0 + length * (1 - np.cos(t)) if at_start else x0 - length * (1 - np.cos(t))
    return xs, np.sin(t)


# --------------------------------------------------------------------------------- the six


def build_cup():
    """Mug: outer Ø80, 95 tall, 4 mm wall, 8 mm base, recessed foot, round rim, C-handle (+x)."""
    profile = g.polyline(
        [(0, 2.0), (29.0, 2.0), (31.0, 0.0)],
        g.arc((36.0, 4.0), 4.0, -90, 0, 6),  # foot fillet to the outer wall
        g.arc((38.0, 93.0), 2.0, 0, 180, 10),  # round rim
        g.arc((32.0, 12.0), 4.0, 0, -90, 6),  # inner fillet to the cavity floor
        [(0, 8.0)],
    )
    body = g.revolve(profile, SEGMENTS)
    th = np.linspace(np.pi / 2, -np.pi / 2, 200)
    e = 2.6
    cx = 40.0 + 26.0 * np.abs(np.cos(th)) ** (2 / e)
    cz = 50.0 + 24.0 * np.sign(np.sin(th)) * np.abs(np.sin(th)) ** (2 / e)
    path = g.polyline([(37.5, 74.0)], np.stack([cx, cz], 1), [(37.5, 26.0)])
    path = g.resample_by_length(path, 64)
    ones = np.ones(len(path))
    handle = g.sweep_planar(path, 6.0 * ones, 3.6 * ones, m=32)
    return g.union([body, handle])


def build_teapot():
    """Teapot: solid glazed body Ø144, lid seam, domed lid + knob, spout (-x), handle (+x); ~205 wide."""
    body_curve = _spline([(52, 0), (61, 8), (68, 24), (72, 45), (71, 64), (65, 84), (55, 100), (44, 110)], 40)
    lid_curve = _spline([(46.5, 117.0), (42, 121), (33, 127), (20, 131.5), (9, 133.5)], 14)
    knob_curve = _spline([(6.5, 136.0), (10.5, 139), (12, 142.5), (11, 146.5), (7, 149), (2.5, 150)], 14)
    profile = g.polyline(
        [(0, 3.0), (45.0, 3.0), (48.0, 0.0)],
        body_curve,
        [(42.5, 112.0), (42.5, 114.0), (46.5, 114.0)],  # lid seam: a step the lid sits in
        lid_curve,
        [(7.0, 134.0)],
        knob_curve,
        [(0, 150.3)],
    )
    body = g.revolve(profile, SEGMENTS)
    spout_path = _spline([(-48, 36), (-70, 46), (-85, 66), (-96, 90), (-104, 108)], 56)
    taper = np.linspace(15.0, 5.5, len(spout_path))
    spout = g.sweep_planar(spout_path, taper, taper, m=32)
    # the spout's bore: a blind hole from the tip (2.2 mm wall) into the body
    tangent = spout_path[-1] - spout_path[-2]
    tangent /= np.linalg.norm(tangent)
    bore_path = np.concatenate([spout_path[10:], spout_path[-1] + np.outer([2.0, 4.0, 6.0], tangent)])
    bore_r = np.concatenate([taper[10:], np.full(3, taper[-1])]) - 2.2
    bore = g.sweep_planar(bore_path, bore_r, bore_r, m=32)
    handle_path = _spline(
        [(44, 98), (62, 103), (80, 99), (90, 82), (90, 56), (82, 37), (70, 28), (58, 25)], 64
    )
    ones = np.ones(len(handle_path))
    handle = g.sweep_planar(handle_path, 7.0 * ones, 5.0 * ones, m=32, exponent=2.4)
    return g.union([body, spout, handle], minus=[bore])


def build_can():
    """Drink can Ø66 x 122: domed base, standing ring, necked shoulder, seam bead, lid panel, no tab."""
    profile = g.polyline(
        [(0, 9.5), (8, 9.2), (14, 8.1), (19, 6.1), (22.5, 3.2)],  # base dome
        g.arc((24.5, 2.0), 2.0, 180, 360, 8),  # standing ring
        [(31.0, 7.5), (32.6, 10.0), (33.0, 12.5)],  # bottom taper
        [(33.0, 104.0), (32.5, 107.5), (30.5, 111.5), (28.3, 114.5), (27.3, 116.5), (27.4, 119.5)],  # neck
        g.arc((26.4, 121.0), 1.0, 0, 180, 8),  # seam bead (rim)
        [(25.0, 117.6), (24.4, 116.6), (0, 116.6)],  # countersink wall and lid panel
    )
    return g.revolve(profile, SEGMENTS)


def build_bottle():
    """Glass bottle Ø70 x 250: thick-walled vessel (outer + inner surface), punted base, neck, lip."""
    z_sh = np.linspace(150, 200, 26)
    r_sh = 13 + 22 * (1 + np.cos(np.pi * (z_sh - 150) / 50)) / 2
    slope = -22 * np.pi / 100 * np.sin(np.pi * (z_sh - 150) / 50)
    wall = np.interp(z_sh, [150, 200], [3.0, 3.5]) * np.sqrt(1 + slope**2)  # radial wall for a normal 3 mm
    outer = g.polyline(
        [(0, 4.0), (14, 3.4), (24, 2.0), (28, 0.0)],  # punt
        g.arc((31.0, 4.0), 4.0, -90, 0, 6),
        [(35.0, 150.0)],
        np.stack([r_sh, z_sh], 1)[1:],
        [(12.5, 236.0), (14.5, 237.5), (14.5, 247.5)],  # lip (finish)
        g.arc((12.0, 247.5), 2.5, 0, 180, 10),
    )
    inner = g.polyline(
        [(9.5, 200.0)],
        np.stack([r_sh - wall, z_sh], 1)[::-1][1:],
        [(32.0, 12.0)],
        g.arc((28.0, 12.0), 4.0, 0, -90, 6),
        [(14.0, 8.6), (0, 9.0)],
    )
    return g.revolve(g.polyline(outer, inner), SEGMENTS)


def build_fork():
    """Fork, 190 long (+x = tines): handle, neck, head and four tines united, then a bent side profile."""
    m = 40
    xb, fb = _round_end(0.0, 8.0, 10, at_start=True)
    xm = np.concatenate([np.arange(9.0, 100.0, 3.0), np.arange(100.0, 147.01, 1.5)])
    x = np.concatenate([xb, xm])
    shrink = np.concatenate([fb, np.ones(len(xm))])
    half_w = PchipInterpolator([8, 60, 100, 118, 132, 141, 147], [11, 9, 6.5, 3.6, 8.5, 12.6, 12.6])(
        np.maximum(x, 8)
    )
    thick = PchipInterpolator([8, 95, 118, 135, 147], [3.2, 3.0, 2.2, 1.9, 1.9])(np.maximum(x, 8))
    hw, th = half_w * shrink, thick * shrink
    main = g.closed_tube(_flat_rings(x, hw, -hw, th, th, np.full(len(x), 4.0), m), [0, 0, 0], [x[-1], 0, 0])
    parts = [main]
    xt_body = np.arange(143.0, 186.0, 1.5)
    xt_tip, ft = _round_end(190.0, 3.0, 7, at_start=False)
    xt = np.concatenate([xt_body, xt_tip])
    ft = np.concatenate([np.ones(len(xt_body)), ft])
    tw = np.interp(xt, [143, 186], [1.75, 1.2]) * ft
    tt = np.interp(xt, [143, 190], [1.65, 1.1])
    for yc in (-10.6, -3.55, 3.55, 10.6):
        rings = _flat_rings(xt, yc + tw, yc - tw, tt, tt, np.full(len(xt), 5.0), 24)
        parts.append(g.closed_tube(rings, [xt[0], yc, 0], [190.0, yc, 0]))
    V, F = g.union(parts)
    xv = V[:, 0]
    V = V.copy()
    V[:, 2] += (
        3.0 * np.clip(1 - xv / 70, 0, None) ** 2
        + 7.0 * _smoothstep((xv - 105) / 45)
        + 1.5 * (np.clip(xv - 150, 0, None) / 40) ** 2
    )
    return V, F


def build_knife():
    """Table knife, 210 long (+x = tip): rounded handle, bolster, wedge blade, rounded tip."""
    m = 48
    xb, fb = _round_end(0.0, 8.0, 10, at_start=True)
    xm = np.concatenate(
        [
            np.arange(9.0, 88.0, 3.0),
            np.arange(88.0, 165.0, 1.5),
            165 + 45 * np.sin(np.linspace(0, np.pi / 2, 45)[:-1]),
        ]
    )
    x = np.concatenate([xb, xm])
    shrink = np.concatenate([fb, np.ones(len(xm))])
    xc = np.maximum(x, 8)
    kx = [8, 90, 96, 102, 110, 130, 165]
    top = PchipInterpolator(kx, [9, 8, 6, 6, 7, 7, 7])(np.minimum(xc, 165))
    bot = PchipInterpolator(kx, [-9, -8, -6, -6, -10, -12, -12])(np.minimum(xc, 165))
    t_top = PchipInterpolator(kx, [10, 9, 6, 5, 2.4, 2.2, 2.0])(np.minimum(xc, 165))
    t_bot = PchipInterpolator(kx, [10, 9, 6, 5, 0.5, 0.35, 0.35])(np.minimum(xc, 165))
    expo = PchipInterpolator(kx, [4, 4, 4, 4, 8, 8, 8])(np.minimum(xc, 165))
    tip = x > 165
    u = np.clip((x - 165) / 45, 0, 1)
    top = np.where(x > 185, 7 - 2 * ((x - 185) / 25) ** 2, top)
    bot = np.where(tip, 5 - 17 * np.sqrt(1 - u**2), bot)
    t_top = np.where(tip, 2.0 - 1.0 * u, t_top)
    t_bot = np.where(tip, 0.35 - 0.05 * u, t_bot)
    mid = (top + bot) / 2
    top, bot = mid + (top - mid) * shrink, mid + (bot - mid) * shrink
    t_top, t_bot = t_top * shrink, t_bot * shrink
    rings = _flat_rings(x, top, bot, t_top, t_bot, expo, m)
    return g.closed_tube(rings, [0, 0, 0], [210.0, 5.0, 0])


BUILTIN_OBJECTS: dict[str, ObjectDef] = {
    "cup": ObjectDef("cup", build_cup, 1.5, False, "ceramic", {}, "ceramic mug with handle"),
    "teapot": ObjectDef("teapot", build_teapot, 1.54, False, "ceramic_glazed", {}, "glazed teapot"),
    "can": ObjectDef(
        "can", build_can, 1.35, False, "polished_aluminium", Z_AXIS_SYMMETRY, "drink can, no tab"
    ),
    "fork": ObjectDef("fork", build_fork, 2.75, False, "steel", {}, "table fork"),
    "knife": ObjectDef("knife", build_knife, 2.75, False, "steel", {}, "table knife"),
    "bottle": ObjectDef(
        "bottle", build_bottle, 1.52, True, "glass", Z_AXIS_SYMMETRY, "thick-walled glass bottle"
    ),
}


@cache
def _built(name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    V, F = BUILTIN_OBJECTS[name].build()
    mesh = g.finalize(V, F)
    out = (np.asarray(mesh.vertices), np.asarray(mesh.faces), np.asarray(mesh.vertex_normals))
    for a in out:
        a.flags.writeable = False
    return out


def build_builtin(name: str) -> ObjectModel:
    """The built-in object ``name`` (one of ``BUILTIN_OBJECTS``) as a fresh ObjectModel (mm)."""
    if name not in BUILTIN_OBJECTS:
        raise ValueError(
            f"unknown built-in object '{name}' (choose from {', '.join(sorted(BUILTIN_OBJECTS))})"
        )
    d = BUILTIN_OBJECTS[name]
    V, F, N = _built(name)
    mesh = trimesh.Trimesh(V.copy(), F.copy(), vertex_normals=N.copy(), process=False)
    return ObjectModel(
        name=d.name,
        mesh_mm=mesh,
        symmetries=copy.deepcopy(d.symmetries),
        prior_eta=d.prior_eta,
        transparent=d.transparent,
        default_material=d.default_material,
    )
