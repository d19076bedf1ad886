"""Procedural HDR lighting: lat-long environment maps (sky gradient, soft boxes, bright blobs) and
optional point / area lights as Mitsuba emitter dicts. Everything is drawn from an explicit generator.

Envmap convention (measured against Mitsuba 3.9's ``envmap`` in tests/datagen/test_sampling.py):
the array is (He, We, 3) linear RGB radiance; the renderer rotates Mitsuba's y-up envmap frame so that
the map's frame has +z up (``datagen.mitsuba_scene.ENV_YUP_TO_ZUP``), then applies ``T_world_env``
(a yaw about world +z). Row i looks at zenith angle ``pi * i / (He - 1)`` (row 0 = zenith, last row =
nadir: Mitsuba's bilinear lookup puts row centres there), column j at ``phi = 2 pi (j + 0.5) / We``,
and the direction in the map's frame is ``(sin phi sin theta, cos phi sin theta, cos theta)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class Environment:
    """One drawn environment. Shape: radiance (He, We, 3) float32; T_world_env (4, 4) float64."""

    radiance: np.ndarray
    T_world_env: np.ndarray
    scale: float
    sources: list[dict] = field(default_factory=list)  # {"kind", "direction_env" [3], "radiance" [3], ...}


def envmap_directions(He: int, We: int) -> np.ndarray:
    """Unit direction of every envmap pixel in the map's z-up frame. Shape: -> (He, We, 3) float64."""
    theta = np.pi * np.arange(He) / (He - 1)
    phi = 2.0 * np.pi * (np.arange(We) + 0.5) / We
    T, P = np.meshgrid(theta, phi, indexing="ij")
    return np.stack([np.sin(P) * np.sin(T), np.cos(P) * np.sin(T), np.cos(T)], axis=-1)


def direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector at azimuth (from +x towards +y) and elevation (above the xy plane). Shape: -> (3,)."""
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def yaw_matrix(yaw_deg: float) -> np.ndarray:
    """Rotation about +z by ``yaw_deg``. Shape: -> (4, 4) float64."""
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def _u(rng: np.random.Generator, r) -> float:
    lo, hi = float(r[0]), float(r[1])
    return lo if lo == hi else float(rng.uniform(lo, hi))


def _rgb(rng: np.random.Generator, r) -> np.ndarray:
    lo, hi = np.asarray(r[0], np.float64), np.asarray(r[1], np.float64)
    return np.array([_u(rng, (a, b)) for a, b in zip(lo, hi)])


def _count(rng: np.random.Generator, r) -> int:
    return int(rng.integers(int(r[0]), int(r[1]) + 1))


def _smooth_inside(margin: np.ndarray, edge: float) -> np.ndarray:
    """Anti-aliased coverage of a region given the signed distance to its edge (> 0 inside)."""
    return np.clip(margin / edge + 0.5, 0.0, 1.0)


def make_environment(cfg: Any, rng: np.random.Generator) -> Environment:
    """Draw an environment map from an ``EnvmapConfig`` (see ``scenes/README.md``, section lighting).

    Draw order: sky, soft boxes, blobs, scale, yaw (fixed, so a seed reproduces the map).
    """
    He, We = int(cfg.resolution[0]), int(cfg.resolution[1])
    d = envmap_directions(He, We)
    px = np.pi / (He - 1)  # angular pixel size (radians), the anti-aliasing width
    elev = np.arcsin(np.clip(d[..., 2], -1.0, 1.0))
    sky = cfg.sky
    zen, hor, gnd = _rgb(rng, sky.zenith), _rgb(rng, sky.horizon), _rgb(rng, sky.ground)
    level, expo = _u(rng, sky.intensity), _u(rng, sky.exponent)
    t = np.clip(np.sin(elev), 0.0, 1.0)[..., None] ** expo
    up = hor * (1.0 - t) + zen * t
    w_up = _smooth_inside(elev, 2.0 * px)[..., None]  # soft horizon
    img = level * (w_up * up + (1.0 - w_up) * gnd)
    sources: list[dict] = []

    sb = cfg.softboxes
    for _ in range(_count(rng, sb.count)):
        az, el = _u(rng, sb.azimuth), _u(rng, sb.elevation)
        w, h = np.radians(_u(rng, sb.width)), np.radians(_u(rng, sb.height))
        L = _u(rng, sb.intensity) * _rgb(rng, sb.color)
        c = direction(az, el)
        e_az = np.cross([0.0, 0.0, 1.0], c)
        e_az = e_az / np.linalg.norm(e_az) if np.linalg.norm(e_az) > 1e-9 else np.array([1.0, 0.0, 0.0])
        e_up = np.cross(c, e_az)
        dc = d @ c
        front = dc > 1e-3
        a = np.where(front, (d @ e_az) / np.maximum(dc, 1e-3), np.inf)
        b = np.where(front, (d @ e_up) / np.maximum(dc, 1e-3), np.inf)
        cov = _smooth_inside(np.tan(w / 2) - np.abs(a), px) * _smooth_inside(np.tan(h / 2) - np.abs(b), px)
        img = img + cov[..., None] * L
        sources.append(
            {
                "kind": "softbox",
                "direction_env": c.tolist(),
                "width_deg": float(np.degrees(w)),
                "height_deg": float(np.degrees(h)),
                "radiance": L.tolist(),
            }
        )

    bl = cfg.blobs
    for _ in range(_count(rng, bl.count)):
        az, el = _u(rng, bl.azimuth), _u(rng, bl.elevation)
        r = np.radians(_u(rng, bl.radius))
        L = _u(rng, bl.intensity) * _rgb(rng, bl.color)
        c = direction(az, el)
        ang = np.arccos(np.clip(d @ c, -1.0, 1.0))
        img = img + _smooth_inside(r - ang, px)[..., None] * L
        sources.append(
            {
                "kind": "blob",
                "direction_env": c.tolist(),
                "radius_deg": float(np.degrees(r)),
                "radiance": L.tolist(),
            }
        )

    scale = _u(rng, cfg.scale)
    T = yaw_matrix(_u(rng, cfg.rotation))
    return Environment(np.ascontiguousarray(img, dtype=np.float32), T, scale, sources)


def _look_at_rotation(forward: np.ndarray) -> np.ndarray:
    """A rotation whose +z column is ``forward`` (unit). Shape: -> (3, 3)."""
    z = forward / np.linalg.norm(forward)
    helper = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.99 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def make_lights(lights_cfg: list, target_m: np.ndarray, rng: np.random.Generator) -> list[dict]:
    """Point lights and rectangular area lights aimed at ``target_m`` -> Mitsuba dicts.

    Point: ``{"type": "point", "position", "intensity"}`` (intensity in W/sr-like units: irradiance at
    distance d is intensity / d^2). Area: a ``rectangle`` shape of side ``size`` facing the target with an
    ``area`` emitter of the drawn radiance; ``to_world`` as a 4x4 nested list (metres).
    """
    out: list[dict] = []
    for lc in lights_cfg:
        for _ in range(_count(rng, lc.count)):
            dist, az, el = _u(rng, lc.distance), _u(rng, lc.azimuth), _u(rng, lc.elevation)
            value = (_u(rng, lc.intensity) * _rgb(rng, lc.color)).tolist()
            pos = np.asarray(target_m, np.float64) + dist * direction(az, el)
            if lc.type == "point":
                out.append(
                    {"type": "point", "position": pos.tolist(), "intensity": {"type": "rgb", "value": value}}
                )
                continue
            side = _u(rng, lc.size)
            T = np.eye(4)
            T[:3, :3] = _look_at_rotation(np.asarray(target_m) - pos) * (side / 2.0)
            T[:3, 3] = pos
            out.append(
                {
                    "type": "rectangle",
                    "to_world": T.tolist(),
                    "emitter": {"type": "area", "radiance": {"type": "rgb", "value": value}},
                }
            )
    return out
