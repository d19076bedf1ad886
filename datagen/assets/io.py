"""Mesh files in and out: user meshes (PLY/OBJ/STL/GLB, any unit) -> mm; the dataset's models/ folder."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from datagen.assets.model import ObjectModel, models_info_entry

UNIT_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
MESH_SUFFIXES = (".ply", ".obj", ".stl", ".glb", ".gltf", ".off")


def load_mesh_file(path: str | Path, unit: str) -> trimesh.Trimesh:
    """Read a triangle mesh (PLY/OBJ/STL/GLB/glTF/OFF) and return it in millimetres.

    Multi-geometry scenes (GLB, OBJ groups) are flattened with their node transforms and
    concatenated. Coincident vertices are merged (trimesh's default processing).
    Raises FileNotFoundError (missing file) or ValueError (unknown unit or format, unreadable or
    corrupt file, no geometry, no faces, non-finite vertices), each naming ``path``.
    """
    path = Path(path)
    if unit not in UNIT_TO_MM:
        raise ValueError(f"{path}: unit must be one of {sorted(UNIT_TO_MM)}, got {unit!r}")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: mesh file not found")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise ValueError(f"{path}: unsupported mesh format '{path.suffix}' (use {', '.join(MESH_SUFFIXES)})")
    try:
        loaded = trimesh.load(str(path), process=False)  # processing would silently drop NaN vertices
    except Exception as e:  # trimesh raises many types for corrupt input
        raise ValueError(f"{path}: cannot read mesh ({type(e).__name__}: {e})") from e
    if isinstance(loaded, trimesh.Scene):
        geoms = [gm for gm in loaded.dump() if isinstance(gm, trimesh.Trimesh) and len(gm.faces)]
        if not geoms:
            raise ValueError(f"{path}: the file holds no triangle geometry")
        mesh = trimesh.util.concatenate(geoms) if len(geoms) > 1 else geoms[0]
    elif isinstance(loaded, trimesh.Trimesh):
        mesh = loaded
    else:
        raise ValueError(f"{path}: no triangle faces (read a {type(loaded).__name__})")
    v = np.asarray(mesh.vertices, np.float64)
    if len(mesh.faces) == 0 or len(v) == 0:
        raise ValueError(f"{path}: mesh has no faces")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{path}: mesh has non-finite vertex coordinates")
    f = np.asarray(mesh.faces, np.int64)
    return trimesh.Trimesh(v * UNIT_TO_MM[unit], f, process=True)


def ply_bytes(mesh_mm: trimesh.Trimesh) -> bytes:
    """Binary little-endian PLY (float32 x y z nx ny nz, int32 triangle lists): what Mitsuba and
    trimesh both read, byte-identical for identical meshes (no comments, no timestamps)."""
    v = np.asarray(mesh_mm.vertices, np.float64)
    n = np.asarray(mesh_mm.vertex_normals, np.float64)
    f = np.asarray(mesh_mm.faces, np.int64)
    if not (np.all(np.isfinite(v)) and np.all(np.isfinite(n))):
        raise ValueError("mesh has non-finite vertices or normals")
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(v)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property float nx\nproperty float ny\nproperty float nz\n"
        f"element face {len(f)}\n"
        "property list uchar int vertex_indices\nend_header\n"
    ).encode("ascii")
    vert = np.concatenate([v, n], axis=1).astype("<f4")
    face = np.zeros(len(f), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    face["n"] = 3
    face["idx"] = f
    return header + vert.tobytes() + face.tobytes()


def write_models(root: str | Path, models: dict[int, ObjectModel], materials: dict[int, dict]) -> None:
    """Write ``models/obj_XXXXXX.ply`` (mm + normals), ``models_info.json`` and ``objects.json``.

    ``materials[obj_id]`` is the objects.json material dict (from ``datagen.materials``). Every file
    is written atomically and byte-deterministically; the JSONs go last, so a reader never sees an
    index naming a model that is not there.
    """
    from datagen import layout  # imported here: layout pulls in polarimetry (torch), meshes alone need not

    missing = sorted(set(models) - set(materials))
    if missing:
        raise ValueError(f"write_models: no material given for obj_id(s) {missing}")
    infos, objects = {}, {}
    for obj_id in sorted(models):
        model = models[obj_id]
        if int(obj_id) < 1:
            raise ValueError(f"write_models: obj_id must be >= 1 (BOP), got {obj_id}")
        data = ply_bytes(model.mesh_mm)
        layout.atomic_write_bytes(layout.model_path(root, obj_id), data)
        infos[str(int(obj_id))] = models_info_entry(model)
        objects[str(int(obj_id))] = {
            "name": model.name,
            "material": materials[obj_id],
            "transparent": bool(model.transparent),
            "prior_eta": float(model.prior_eta),
        }
    layout.write_json(Path(root) / layout.MODELS_INFO, infos)
    layout.write_json(Path(root) / layout.OBJECTS, objects)
