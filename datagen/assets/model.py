"""``ObjectModel`` (one object's mesh in mm + what the generator needs to know about it) and its BOP entry."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh
from scipy.spatial import ConvexHull
from scipy.spatial.distance import cdist

from datagen.assets.geometry import DEFAULT_CREASE_DEG, finalize, welded


@dataclass
class ObjectModel:
    """One object model.

    ``mesh_mm``: triangle mesh in millimetres, bounding-box centre at the origin for built-ins, with
    ``vertex_normals`` for smooth shading (vertices are duplicated along sharp creases, so the render
    mesh itself is not watertight by index; ``solid_mm()`` welds it back into the closed solid).
    ``symmetries``: BOP keys ``symmetries_discrete`` (list of flattened row-major 4x4, t in mm)
    and/or ``symmetries_continuous`` (list of {"axis": [3], "offset": [3] mm}); empty if none.
    ``prior_eta``: the real refractive index the physical normal priors use for this object.
    ``default_material``: a preset name of ``datagen.materials.MATERIAL_PRESETS``.
    """

    name: str
    mesh_mm: trimesh.Trimesh
    symmetries: dict = field(default_factory=dict)
    prior_eta: float = 1.5
    transparent: bool = False
    default_material: str = "ceramic"

    def solid_mm(self) -> trimesh.Trimesh:
        """The closed solid (coincident vertices merged): for volumes, stable poses, collisions."""
        return welded(self.mesh_mm)


def model_from_mesh(
    name: str,
    mesh_mm: trimesh.Trimesh,
    *,
    prior_eta: float,
    transparent: bool = False,
    default_material: str = "ceramic",
    symmetries: dict | None = None,
    center: bool = True,
    crease_deg: float = DEFAULT_CREASE_DEG,
) -> ObjectModel:
    """Wrap a user mesh (e.g. from ``load_mesh_file``) as an ObjectModel ready for ``write_models``.

    Fixes inconsistent winding, orients a closed mesh outward, moves the bounding-box centre to
    the origin (``center``; the written PLY then defines the object frame of the ground truth)
    and splits vertex normals at creases sharper than ``crease_deg``. ``symmetries`` are taken as
    given (BOP keys, in the frame after centring).
    """
    m = trimesh.Trimesh(np.asarray(mesh_mm.vertices), np.asarray(mesh_mm.faces), process=True)
    if not m.is_winding_consistent:
        trimesh.repair.fix_winding(m)
    out = finalize(m.vertices, m.faces, crease_deg=crease_deg, center=center)
    return ObjectModel(
        name, out, dict(symmetries or {}), float(prior_eta), bool(transparent), default_material
    )


def diameter_mm(vertices: np.ndarray) -> float:
    """Largest distance between two vertices, exact: the farthest pair lies on the convex hull.

    Shape: vertices (N, 3) -> float.
    """
    v = np.asarray(vertices, np.float64)
    try:
        v = v[ConvexHull(v).vertices]
    except Exception:  # flat or degenerate point sets: fall back to all points
        pass
    best = 0.0
    for i in range(0, len(v), 2048):  # chunked so big hulls stay within memory
        best = max(best, float(cdist(v[i : i + 2048], v).max()))
    return best


def models_info_entry(model: ObjectModel) -> dict:
    """The BOP models_info.json entry of a model (mm): diameter, min_x/y/z, size_x/y/z, symmetries."""
    v = np.asarray(model.mesh_mm.vertices, np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    info = {"diameter": diameter_mm(v)}
    for k, ax in enumerate("xyz"):
        info[f"min_{ax}"] = float(lo[k])
        info[f"size_{ax}"] = float(hi[k] - lo[k])
    for key in ("symmetries_discrete", "symmetries_continuous"):
        if model.symmetries.get(key):
            info[key] = model.symmetries[key]
    return info
