"""FrameSpec -> Mitsuba scene dict (validation of the spec's camera and geometry included).

Conventions (verified numerically in tests/datagen/test_render.py):

* Camera: OpenCV ``T_world_cam`` (x right, y down, z forward) -> Mitsuba's camera frame (x left,
  y up, z forward) by flipping x and y: ``to_world = T_world_cam @ diag(-1, -1, 1, 1)``.
* Intrinsics: ``fov = 2 atan(W / (2 fx))`` on the x axis; pixel (u, v) is centred at integer
  coordinates while Mitsuba's film puts it at ((u + 0.5) / W, (v + 0.5) / H), so the principal point
  offsets (fractions of the film size, measured from the film centre) are
  ``principal_point_offset_x = -(cx - (W - 1) / 2) / W`` and ``_y = -(cy - (H - 1) / 2) / H``
  (negative: Mitsuba shifts the image, not the principal point).
* Objects: PLY in mm -> ``to_world = T_world_obj @ scale(1e-3)``; the PLY's vertex normals are the
  shading normals (``face_normals`` False).
* Environment: ``lighting.envmap`` is lat-long with its top row at world +z (zenith). Mitsuba's
  envmap frame is y-up, so it is rotated +90 deg about x (local +y -> world +z) before
  ``lighting.T_world_env``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .spec import CameraSpec, FrameSpec

CV_TO_MITSUBA_CAM = np.diag([-1.0, -1.0, 1.0, 1.0])  # OpenCV camera axes -> Mitsuba camera axes
ENV_YUP_TO_ZUP = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)
NEAR_CLIP_M = 1e-3
FAR_CLIP_M = 1e4

INSTANCE_KEY = "instance_{:04d}"
SHAPE_KEY = "shape_{:04d}"
EMITTER_KEY = "emitter_{:04d}"
ENVIRONMENT_EMITTERS = {"envmap", "constant"}


def require_variant(variant: str) -> None:
    """Activate ``variant`` (an LLVM spectral polarised one; scalar variants are refused)."""
    import mitsuba as mi

    if not (variant.startswith("llvm_") and variant.endswith("spectral_polarized")):
        raise ValueError(
            f"render.variant: expected an LLVM spectral polarised variant (llvm_ad_spectral_polarized), "
            f"got {variant!r}"
        )
    if mi.variant() != variant:
        mi.set_variant(variant)


def check_rigid(T: np.ndarray, name: str, atol: float = 1e-6) -> np.ndarray:
    """A finite (4, 4) rotation + translation, else ValueError naming ``name``."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{name}: expected a finite (4, 4) rigid transform, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=atol) or np.linalg.det(R) < 0:
        raise ValueError(f"{name}: rotation part is not a proper rotation (no scale or reflection allowed)")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{name}: last row must be (0, 0, 0, 1)")
    return T


def check_camera(camera: CameraSpec) -> np.ndarray:
    """Validate K / size / pose; return K as float64. Skew and non-square pixels are rejected."""
    W, H = int(camera.width), int(camera.height)
    if W <= 0 or H <= 0 or W != camera.width or H != camera.height:
        raise ValueError(
            f"camera.width/height: must be positive integers, got {camera.width} x {camera.height}"
        )
    K = np.asarray(camera.K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"camera.K: expected a finite (3, 3) matrix, got shape {K.shape}")
    if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise ValueError(f"camera.K: last row must be (0, 0, 1) and K[1, 0] = 0, got {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"camera.K: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    if abs(K[0, 1]) > 1e-9 * K[0, 0]:
        raise ValueError(
            f"camera.K: skew K[0, 1] = {K[0, 1]} is not supported (Mitsuba's perspective sensor)"
        )
    if abs(K[0, 0] - K[1, 1]) > 1e-9 * K[0, 0]:
        raise ValueError(f"camera.K: non-square pixels (fx={K[0, 0]} != fy={K[1, 1]}) are not supported")
    check_rigid(camera.T_world_cam, "camera.T_world_cam")
    return K


def principal_point_offsets(K: np.ndarray, width: int, height: int) -> tuple[float, float]:
    """Mitsuba's (principal_point_offset_x, _y) for OpenCV principal point (cx, cy) (module docstring)."""
    return -(K[0, 2] - (width - 1) / 2) / width, -(K[1, 2] - (height - 1) / 2) / height


def sensor_dict(camera: CameraSpec, spp: int) -> dict:
    import mitsuba as mi

    K = check_camera(camera)
    W, H = int(camera.width), int(camera.height)
    ppx, ppy = principal_point_offsets(K, W, H)
    to_world = np.asarray(camera.T_world_cam, dtype=np.float64) @ CV_TO_MITSUBA_CAM
    return {
        "type": "perspective",
        "fov_axis": "x",
        "fov": float(np.degrees(2.0 * np.arctan(W / (2.0 * K[0, 0])))),
        "principal_point_offset_x": float(ppx),
        "principal_point_offset_y": float(ppy),
        "near_clip": NEAR_CLIP_M,
        "far_clip": FAR_CLIP_M,
        "to_world": mi.ScalarTransform4f(to_world.tolist()),
        # box filter of radius 0.5: every sample lands in exactly one pixel (no splatting across pixels)
        "film": {
            "type": "hdrfilm",
            "width": W,
            "height": H,
            "rfilter": {"type": "box"},
            "pixel_format": "rgb",
        },
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }


def _to_mitsuba(obj: Any, key: str | None = None) -> Any:
    """Spec dicts -> load_dict input: 4x4 ``to_world`` lists/arrays become transforms, arrays lists."""
    import mitsuba as mi

    if isinstance(obj, dict):
        return {k: _to_mitsuba(v, k) for k, v in obj.items()}
    if key == "to_world" and isinstance(obj, list | tuple | np.ndarray):
        T = np.asarray(obj, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"to_world: expected a finite 4x4 matrix, got shape {T.shape}")
        return mi.ScalarTransform4f(T.tolist())
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, list | tuple):
        return [_to_mitsuba(v) for v in obj]
    return obj


def envmap_dict(lighting) -> dict | None:
    import mitsuba as mi

    if lighting.envmap is None:
        return None
    env = np.asarray(lighting.envmap)
    if env.ndim != 3 or env.shape[2] != 3 or env.shape[0] < 2 or env.shape[1] < 2:
        raise ValueError(f"lighting.envmap: expected (He, We, 3) linear RGB, got shape {env.shape}")
    if not np.all(np.isfinite(env)) or np.any(env < 0):
        raise ValueError("lighting.envmap: radiance must be finite and non-negative")
    if not np.isfinite(lighting.envmap_scale) or lighting.envmap_scale < 0:
        raise ValueError(f"lighting.envmap_scale: must be finite and >= 0, got {lighting.envmap_scale}")
    T_env = (
        np.eye(4)
        if lighting.T_world_env is None
        else check_rigid(lighting.T_world_env, "lighting.T_world_env")
    )
    return {
        "type": "envmap",
        "bitmap": mi.Bitmap(np.ascontiguousarray(env, dtype=np.float32)),
        "scale": float(lighting.envmap_scale),
        "to_world": mi.ScalarTransform4f((T_env @ ENV_YUP_TO_ZUP).tolist()),
    }


def instance_to_world(T_world_obj: np.ndarray) -> np.ndarray:
    """PLY (mm) -> world (m): T_world_obj @ scale(1e-3)."""
    return np.asarray(T_world_obj, dtype=np.float64) @ np.diag([1e-3, 1e-3, 1e-3, 1.0])


def scene_dict(spec: FrameSpec) -> dict:
    """The full Mitsuba scene dict of a frame: stokes(path) integrator, sensor, shapes, lights.

    Instances are keyed ``instance_{i:04d}`` (i = index into ``spec.instances``), so a loaded
    shape's ``id()`` maps back to its instance.
    """
    import mitsuba as mi

    r = spec.render
    if int(r.spp) < 1:
        raise ValueError(f"render.spp: must be >= 1, got {r.spp}")
    if int(r.max_depth) < 1 and int(r.max_depth) != -1:
        raise ValueError(f"render.max_depth: must be >= 1 (or -1 for unlimited), got {r.max_depth}")
    d: dict[str, Any] = {
        "type": "scene",
        "integrator": {"type": "stokes", "integrator": {"type": "path", "max_depth": int(r.max_depth)}},
        "sensor": sensor_dict(spec.camera, r.spp),
    }
    for i, inst in enumerate(spec.instances):
        path = Path(inst.mesh_path)
        if not path.is_file():
            raise FileNotFoundError(f"instances[{i}].mesh_path: no such file {path}")
        T = check_rigid(inst.T_world_obj, f"instances[{i}].T_world_obj")
        if not isinstance(inst.bsdf, dict) or "type" not in inst.bsdf:
            raise ValueError(f"instances[{i}].bsdf: expected a Mitsuba BSDF dict with a 'type'")
        d[INSTANCE_KEY.format(i)] = {
            "type": "ply",
            "filename": str(path),
            "face_normals": False,
            "to_world": mi.ScalarTransform4f(instance_to_world(T).tolist()),
            "bsdf": _to_mitsuba(inst.bsdf),
        }
    for j, sh in enumerate(spec.shapes):
        if not isinstance(sh.mitsuba, dict) or "type" not in sh.mitsuba:
            raise ValueError(f"shapes[{j}].mitsuba: expected a Mitsuba shape dict with a 'type'")
        d[SHAPE_KEY.format(j)] = _to_mitsuba(sh.mitsuba)
    env = envmap_dict(spec.lighting)
    if env is not None:
        d["envmap"] = env
    n_env = int(env is not None)
    for k, em in enumerate(spec.lighting.emitters):
        if not isinstance(em, dict) or "type" not in em:
            raise ValueError(
                f"lighting.emitters[{k}]: expected a Mitsuba emitter or shape dict with a 'type'"
            )
        n_env += em["type"] in ENVIRONMENT_EMITTERS
        if n_env > 1:  # Mitsuba allows one environment emitter per scene
            raise ValueError(
                f"lighting.emitters[{k}]: a second environment emitter ({em['type']}); at most one"
            )
        d[EMITTER_KEY.format(k)] = _to_mitsuba(em)
    return d
