"""Tiny hand-built FrameSpecs for the renderer tests (meshes written with trimesh into tmp folders)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from datagen.spec import CameraSpec, FrameSpec, InstanceSpec, LightingSpec, RenderSpec, ShapeSpec


def write_ply_mm(path: Path, mesh: trimesh.Trimesh) -> Path:
    """Binary PLY in mm with vertex normals (what the dataset's models/ hold)."""
    data = trimesh.exchange.ply.export_ply(mesh, encoding="binary", vertex_normal=True)
    Path(path).write_bytes(data)
    return Path(path)


def sphere_ply(tmp: Path, radius_mm: float = 40.0, subdiv: int = 5, name: str = "sphere.ply") -> Path:
    return write_ply_mm(tmp / name, trimesh.creation.icosphere(subdivisions=subdiv, radius=radius_mm))


def box_ply(tmp: Path, extents_mm=(60.0, 40.0, 30.0), name: str = "box.ply") -> Path:
    """A flat-shaded box: vertices split per face so vertex normals = face normals (sharp edges)."""
    box = trimesh.creation.box(extents=extents_mm)
    box.unmerge_vertices()
    flat = trimesh.Trimesh(
        box.vertices, box.faces, vertex_normals=np.repeat(box.face_normals, 3, 0), process=False
    )
    return write_ply_mm(tmp / name, flat)


def look_at_cv(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV T_world_cam (x right, y down, z forward) looking from ``eye`` at ``target``."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def intrinsics(width: int, height: int, fov_x_deg: float, dcx: float = 0.0, dcy: float = 0.0) -> np.ndarray:
    fx = width / (2.0 * np.tan(np.radians(fov_x_deg) / 2.0))
    return np.array([[fx, 0.0, (width - 1) / 2 + dcx], [0.0, fx, (height - 1) / 2 + dcy], [0.0, 0.0, 1.0]])


def pose(R: np.ndarray | None = None, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T


def rot(axis, angle_rad: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(angle_rad, axis)[:3, :3]


def frame_spec(
    instances: list[InstanceSpec],
    T_world_cam: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    *,
    shapes: list[ShapeSpec] | None = None,
    lighting: LightingSpec | None = None,
    spp: int = 16,
    max_depth: int = 8,
    seed: int = 3,
) -> FrameSpec:
    return FrameSpec(
        scene_id=0,
        im_id=0,
        camera=CameraSpec(K=K, width=width, height=height, T_world_cam=T_world_cam),
        instances=instances,
        shapes=shapes or [],
        lighting=lighting
        or LightingSpec(emitters=[{"type": "constant", "radiance": {"type": "rgb", "value": 1.0}}]),
        render=RenderSpec(spp=spp, max_depth=max_depth, seed=seed),
        seed=seed,
    )


def plane_shape(z_m: float = 0.0, size_m: float = 1.0, reflectance: float = 0.5) -> ShapeSpec:
    T = np.diag([size_m, size_m, 1.0, 1.0])
    T[2, 3] = z_m
    return ShapeSpec(
        mitsuba={
            "type": "rectangle",
            "to_world": T.tolist(),
            "bsdf": {"type": "pplastic", "diffuse_reflectance": {"type": "rgb", "value": reflectance}},
        },
        name="support",
    )


DIELECTRIC_15 = {"type": "dielectric", "int_ior": 1.5, "ext_ior": 1.0}
BLACK_PPLASTIC_15 = {
    "type": "pplastic",
    "diffuse_reflectance": {"type": "rgb", "value": 0.0},
    "int_ior": 1.5,
    "alpha": 0.001,
}
