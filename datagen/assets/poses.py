"""Resting poses on a table and surface sampling of object models (deterministic)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import trimesh

from datagen.assets.geometry import welded
from datagen.assets.model import ObjectModel
from polar6d.cache import cache_root, store_npz

_POSE_CACHE: dict[str, tuple[np.ndarray, np.ndarray]] = {}


def cache_dir() -> Path:
    """On-disk cache of stable poses: ``stable_poses`` under ``polar6d.cache.cache_root()``.

    trimesh's topple analysis takes 1-5 s per object (most of ``polar6d generate``'s start-up);
    its result depends only on the mesh, ``min_probability`` and the trimesh version (all in the key).
    """
    return cache_root() / "stable_poses"


def _disk_load(key: str) -> tuple[np.ndarray, np.ndarray] | None:
    path = cache_dir() / f"{hashlib.sha256(key.encode()).hexdigest()}.npz"
    try:
        with np.load(path) as z:
            T, p = np.asarray(z["T"], np.float64), np.asarray(z["p"], np.float64)
        if T.ndim == 3 and T.shape[1:] == (4, 4) and p.shape == (len(T),) and np.isfinite(T).all():
            return T, p
    except Exception:  # noqa: BLE001 - a missing or damaged cache entry is simply recomputed
        pass
    return None


def _disk_store(key: str, T: np.ndarray, p: np.ndarray) -> None:
    store_npz(cache_dir() / f"{hashlib.sha256(key.encode()).hexdigest()}.npz", T=T, p=p)


def _mesh_key(mesh: trimesh.Trimesh) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, np.int64).tobytes())
    return h.hexdigest()


def stable_poses(mesh_mm: trimesh.Trimesh, min_probability: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Quasi-static resting poses on the plane z = 0 and the probability of landing in each.

    Uses trimesh's topple analysis on the convex hull with the uniform-density centre of mass of
    the welded solid (no centre-of-mass noise, so it is deterministic), keeps poses with
    probability > ``min_probability``, renormalises, and sorts by probability (then by the
    matrix, for ties). Each transform T_table_obj rotates the object and lifts it so its lowest
    vertex touches z = 0 (translation in mm, x = y = 0). Cached per mesh content in memory and on
    disk (``cache_dir()``).
    Shape: -> transforms (P, 4, 4) float64, probabilities (P,) summing to 1.
    """
    key = f"{_mesh_key(mesh_mm)}:{min_probability!r}:trimesh-{trimesh.__version__}"
    if key not in _POSE_CACHE and (cached := _disk_load(key)) is not None:
        cached[0].flags.writeable = False
        cached[1].flags.writeable = False
        _POSE_CACHE[key] = cached
    if key not in _POSE_CACHE:
        solid = welded(mesh_mm)
        com = solid.center_mass if solid.is_volume else solid.convex_hull.center_mass
        T, p = trimesh.poses.compute_stable_poses(
            solid, center_mass=com, sigma=0.0, n_samples=1, threshold=0.0, seed=0
        )
        T, p = np.asarray(T, np.float64).reshape(-1, 4, 4), np.asarray(p, np.float64)
        keep = p > min_probability
        T, p = T[keep], p[keep] / p[keep].sum()
        v = np.asarray(solid.vertices, np.float64)
        for k in range(len(T)):  # rest exactly on z = 0 on the real vertices, not only the hull
            T[k, :3, 3] = 0.0
            T[k, 2, 3] = -float((v @ T[k, :3, :3].T)[:, 2].min())
        order = np.lexsort(tuple(np.round(T.reshape(len(T), -1), 9).T[::-1]) + (-np.round(p, 12),))
        T, p = T[order], p[order]
        _disk_store(key, T, p)
        T.flags.writeable = False
        p.flags.writeable = False
        _POSE_CACHE[key] = (T, p)
    T, p = _POSE_CACHE[key]
    return T.copy(), p.copy()


def sample_surface_points(
    model: ObjectModel | trimesh.Trimesh, n: int, rng: np.random.Generator
) -> np.ndarray:
    """``n`` points drawn uniformly (by area) on the model's surface, in mm.

    Shape: -> (n, 3) float64.
    """
    mesh = model.mesh_mm if isinstance(model, ObjectModel) else model
    tri = np.asarray(mesh.triangles, np.float64)
    area = np.asarray(mesh.area_faces, np.float64)
    face = rng.choice(len(tri), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    flip = r1 + r2 > 1
    r1, r2 = np.where(flip, 1 - r1, r1), np.where(flip, 1 - r2, r2)
    t = tri[face]
    return t[:, 0] + r1[:, None] * (t[:, 1] - t[:, 0]) + r2[:, None] * (t[:, 2] - t[:, 0])
