"""The contract between scene sampling and the renderer: one fully resolved frame, and what it renders.

Sampling (``sampling.py``) turns a scene config + a seeded generator into a ``FrameSpec``; the
renderer (``render.py``) turns a ``FrameSpec`` into a ``FrameRender``; the writer (``writer.py``)
stores a ``FrameRender`` in the dataset layout (``layout.py``). Everything in a FrameSpec is plain
data (numpy, str, int, float, dict), so it pickles to workers and hashes reproducibly.

Frames and units: world frame z up, metres; camera poses are OpenCV (x right, y down, z forward);
object meshes are stored in mm (BOP) and scaled by 1e-3 in ``T_world_obj``'s consumer.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class CameraSpec:
    """Pinhole camera. ``K`` has square pixels and no skew (Mitsuba's perspective sensor)."""

    K: np.ndarray  # (3, 3) float64, pixels; principal point may be off centre
    width: int
    height: int
    T_world_cam: np.ndarray  # (4, 4) float64, metres, OpenCV camera axes


@dataclass
class InstanceSpec:
    """One object instance in the frame."""

    obj_id: int
    mesh_path: str  # PLY in mm with vertex normals (the dataset's models/obj_XXXXXX.ply)
    T_world_obj: np.ndarray  # (4, 4) float64; translation in metres, rotation only (no scale)
    bsdf: dict  # a Mitsuba BSDF dict (polarisation-aware: conductor, dielectric, pplastic, ...)


@dataclass
class ShapeSpec:
    """A non-annotated shape: support plane, background walls, distractors."""

    mitsuba: dict  # a full Mitsuba shape dict (type, to_world as a 4x4 list in metres, bsdf, ...)
    name: str = "shape"


@dataclass
class LightingSpec:
    """At most one environment map (Mitsuba allows one) plus any number of other emitters."""

    envmap: np.ndarray | None = None  # (He, We, 3) float32 linear RGB radiance, lat-long
    envmap_scale: float = 1.0
    T_world_env: np.ndarray | None = None  # (4, 4) rotation of the environment
    emitters: list[dict] = field(default_factory=list)  # Mitsuba emitter dicts (point, spot, area shapes)


@dataclass
class RenderSpec:
    variant: str = "llvm_ad_spectral_polarized"
    spp: int = 64
    max_depth: int = 8
    seed: int = 0  # Mitsuba's sampler seed, derived from (dataset seed, scene, frame)


@dataclass
class FrameSpec:
    scene_id: int
    im_id: int
    camera: CameraSpec
    instances: list[InstanceSpec]
    shapes: list[ShapeSpec]
    lighting: LightingSpec
    render: RenderSpec
    seed: int  # the frame's seed (everything in this spec was drawn from it)


@dataclass
class FrameRender:
    """What one frame renders to, all (H, W[, ...]) in the image, camera frame OpenCV.

    Stokes are linear, in the project's per-ray convention (Mitsuba's S2 and S3 negated), before any
    sensor model; colour channels last in the stored RGB space (see render.py's docstring).
    Ground truth comes from pixel-centre ray casts (exact, not filter-blended).
    """

    stokes: np.ndarray  # (4, H, W, 3) float32: S0, S1, S2, S3 x (R, G, B)
    visib_index: np.ndarray  # (H, W) int32: index into FrameSpec.instances of the visible instance, -1 none
    amodal_masks: np.ndarray  # (N, H, W) bool: instance alone in the scene
    depth_m: np.ndarray  # (H, W) float32 z-depth of the first hit (objects and support), 0 = no hit
    normals_cam: np.ndarray  # (H, W, 3) float32 shading normals of visible objects, facing camera; 0 else
    nocs: np.ndarray  # (H, W, 3) float32 in [0, 1] by the model's box (models_info); 0 off-object
    T_cam_obj: np.ndarray  # (N, 4, 4) float64, translation in metres
    extras: dict = field(default_factory=dict)  # e.g. timings
