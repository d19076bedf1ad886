"""The renderer: FrameSpec -> FrameRender (polarised Stokes + exact pixel-centre ground truth).

The one place datagen calls Mitsuba (scene dicts: ``mitsuba_scene.py``). Variant
``llvm_ad_spectral_polarized`` with ``stokes(path)``, box reconstruction filter, seed
``spec.render.seed``; results are bitwise identical for any render thread count.

Stored Stokes (``FrameRender.stokes``, (4, H, W, 3) float32):

* per-ray frame of DESIGN.md: Mitsuba's per-ray Stokes with S2 and S3 negated (its basis has y up);
* colour = **camera RGB** of ``polarimetry.spectral.DEFAULT_CAMERA`` ("Nikon 5100 (NPL)"):
  Mitsuba's linear sRGB -> XYZ (exact inverse of its matrix) -> non-negative NNLS-fitted
  XYZ -> camera matrix, white-balanced so sRGB white stays (1, 1, 1). Unlike sRGB, this keeps
  S0 >= sqrt(S1^2 + S2^2) in every channel (see ``polarimetry/spectral.py``).

Ground truth is cast at pixel centres along d = K^-1 (u, v, 1) (the same rays as the Mitsuba
sensor's film positions ((u + 0.5) / W, (v + 0.5) / H)), never from filter-blended AOVs:
visible instance, amodal masks (all surfaces along each ray, layer by layer), z-depth of any
first hit, camera-frame shading normals (flipped where a back face was hit), NOCS by the model box
(``models_info.json`` beside the mesh, else the PLY's vertex bounds) and T_cam_obj.
"""

from __future__ import annotations

import math
import time
from functools import lru_cache
from pathlib import Path

import numpy as np

from polarimetry import aolp, dolp, inverse_model
from polarimetry.spectral import DEFAULT_CAMERA, stokes_srgb_to_camera

from .mitsuba_scene import INSTANCE_KEY, check_camera, require_variant, scene_dict
from .spec import FrameRender, FrameSpec

__all__ = ["render_frame", "render_stokes_only", "validate_render", "model_box_mm", "MAX_GT_LAYERS"]

STOKES_NAMES = [[f"S{i}.{c}" for c in "RGB"] for i in range(4)]
MITSUBA_TO_PROJECT_SIGN = np.array([1.0, 1.0, -1.0, -1.0], dtype=np.float32)  # S0..S3: y-up -> y-down basis
MAX_GT_LAYERS = 256  # surfaces followed along one ray for the amodal masks
OPAQUE_KINDS = {"conductor", "roughconductor", "pplastic"}
CONDUCTOR_KINDS = {"conductor", "roughconductor"}


class _Threads:
    """Set Dr.Jit's LLVM worker count for a block and restore it afterwards."""

    def __init__(self, n: int | None):
        self.n, self.prev = n, None

    def __enter__(self):
        import drjit as dr

        if self.n is not None:
            if int(self.n) < 1:
                raise ValueError(f"threads: must be >= 1, got {self.n}")
            self.prev = dr.thread_count()
            dr.set_thread_count(int(self.n))
        return self

    def __exit__(self, *exc):
        import drjit as dr

        if self.prev is not None:
            dr.set_thread_count(self.prev)


def _load(spec: FrameSpec):
    import mitsuba as mi

    require_variant(spec.render.variant)
    return mi.load_dict(scene_dict(spec))


def _render_film(scene, spec: FrameSpec):
    """mi.render + the developed film bitmap as {channel name: (H, W) float32}."""
    import mitsuba as mi

    mi.render(scene, spp=int(spec.render.spp), seed=int(spec.render.seed))
    bmp = scene.sensors()[0].film().bitmap()
    names = [f.name for f in bmp.struct_()]
    arr = np.array(bmp, copy=False)
    return {n: arr[..., i] for i, n in enumerate(names)}


def _stokes_from_film(chans: dict[str, np.ndarray], camera: str) -> np.ndarray:
    missing = [n for row in STOKES_NAMES for n in row if n not in chans]
    if missing:
        raise RuntimeError(f"Mitsuba film lacks Stokes channels {missing}; got {sorted(chans)}")
    S = np.stack([np.stack([chans[n] for n in row], axis=-1) for row in STOKES_NAMES], axis=0)
    S = S.astype(np.float32) * MITSUBA_TO_PROJECT_SIGN[:, None, None, None]
    return S if camera == "srgb" else stokes_srgb_to_camera(S, camera).astype(np.float32)


@lru_cache(maxsize=64)
def _ply_bounds_mm(path: str, mtime_ns: int) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    mesh = trimesh.load(path, process=False, force="mesh")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if v.size == 0 or not np.all(np.isfinite(v)):
        raise ValueError(f"{path}: mesh has no finite vertices")
    return v.min(0), v.max(0) - v.min(0)


def model_box_mm(mesh_path: str | Path, obj_id: int) -> tuple[np.ndarray, np.ndarray]:
    """(min_xyz, size_xyz) in mm of the NOCS box: ``models_info.json`` beside the mesh, else PLY bounds."""
    from .layout import read_json

    path = Path(mesh_path)
    info_path = path.parent / "models_info.json"
    if info_path.is_file():
        info = read_json(info_path).get(str(int(obj_id)))
        if info is not None:
            try:
                mn = np.array([info["min_x"], info["min_y"], info["min_z"]], dtype=np.float64)
                size = np.array([info["size_x"], info["size_y"], info["size_z"]], dtype=np.float64)
            except KeyError as e:
                raise ValueError(f"{info_path}: obj {obj_id} lacks {e}") from e
            return mn, size
    return _ply_bounds_mm(str(path), path.stat().st_mtime_ns)


def pixel_rays_cam(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Unit rays d = normalise(K^-1 (u, v, 1)) at pixel centres, OpenCV camera frame. (H*W, 3) float64."""
    v, u = np.mgrid[0:height, 0:width]
    uv1 = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1).astype(np.float64)
    d = uv1 @ np.linalg.inv(K).T
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _instance_lookup(scene, n_instances: int):
    """[(instance index, ShapePtr)] of the loaded instance shapes."""
    import mitsuba as mi

    keys = {INSTANCE_KEY.format(i): i for i in range(n_instances)}
    out = [(keys[s.id()], mi.ShapePtr(s)) for s in scene.shapes() if s.id() in keys]
    if len(out) != n_instances:
        raise RuntimeError(f"scene has {len(out)} of {n_instances} instance shapes")
    return out


def _instance_index(si, lookup):
    import drjit as dr
    import mitsuba as mi

    idx = dr.full(mi.Int32, -1, dr.width(si.t))
    for i, ptr in lookup:
        idx = dr.select(si.shape == ptr, i, idx)
    return idx


def _np3(v) -> np.ndarray:
    return np.array(v, dtype=np.float64).reshape(3, -1).T


def ground_truth(scene, spec: FrameSpec) -> dict:
    """Pixel-centre ray casts: visible index, amodal masks, depth, normals, NOCS. See module docstring.

    Shape:
        visib_index (H, W) int32, amodal_masks (N, H, W) bool, depth_m (H, W) float32,
        normals_cam (H, W, 3) float32, nocs (H, W, 3) float32.
    """
    import drjit as dr
    import mitsuba as mi

    cam = spec.camera
    K = check_camera(cam)
    W, H, N = int(cam.width), int(cam.height), len(spec.instances)
    T_wc = np.asarray(cam.T_world_cam, dtype=np.float64)
    R_wc, o_w = T_wc[:3, :3], T_wc[:3, 3]
    d_cam = pixel_rays_cam(K, W, H)
    d_w = d_cam @ R_wc.T
    ray = mi.Ray3f(
        mi.Point3f(*[np.full(W * H, c, dtype=np.float32) for c in o_w]),
        mi.Vector3f(*d_w.T.astype(np.float32)),
    )
    lookup = _instance_lookup(scene, N)

    si = scene.ray_intersect(ray)
    hit = np.array(si.is_valid(), dtype=bool)
    t = np.array(si.t, dtype=np.float64)
    vis = np.array(_instance_index(si, lookup), dtype=np.int32)
    vis[~hit] = -1
    depth = np.where(hit, t * d_cam[:, 2], 0.0)
    n_sh = _np3(si.sh_frame.n)
    n_geo = _np3(si.n)
    back = (n_geo * d_w).sum(1) > 0  # a back face was hit: the renderer's shading frame faces away
    n_sh = np.where(back[:, None], -n_sh, n_sh)
    n_cam = n_sh @ R_wc
    n_cam /= np.maximum(np.linalg.norm(n_cam, axis=1, keepdims=True), 1e-12)
    on_obj = vis >= 0
    normals = np.where(on_obj[:, None], n_cam, 0.0)

    nocs = np.zeros((W * H, 3))
    p_w = o_w + np.where(hit, t, 0.0)[:, None] * d_w
    for i, inst in enumerate(spec.instances):
        m = vis == i
        if not m.any():
            continue
        T_wo = np.asarray(inst.T_world_obj, dtype=np.float64)
        p_obj_mm = (p_w[m] - T_wo[:3, 3]) @ T_wo[:3, :3] * 1e3
        mn, size = model_box_mm(inst.mesh_path, inst.obj_id)
        nocs[m] = np.clip((p_obj_mm - mn) / np.where(size > 0, size, 1.0), 0.0, 1.0)

    # amodal: follow every ray through all surfaces; each instance it crosses owns the pixel
    amodal = np.zeros((N, W * H), dtype=bool)
    pix = np.arange(W * H)
    amodal[vis[on_obj], pix[on_obj]] = True
    active = mi.Bool(hit)
    layers = 1
    while layers < MAX_GT_LAYERS and dr.any(active):
        ray = si.spawn_ray(ray.d)
        si = scene.ray_intersect(ray, active)
        active = active & si.is_valid()
        idx = np.array(dr.select(active, _instance_index(si, lookup), -1), dtype=np.int32)
        m = idx >= 0
        amodal[idx[m], pix[m]] = True
        layers += 1
    return {
        "visib_index": vis.reshape(H, W),
        "amodal_masks": amodal.reshape(N, H, W),
        "depth_m": depth.reshape(H, W).astype(np.float32),
        "normals_cam": normals.reshape(H, W, 3).astype(np.float32),
        "nocs": nocs.reshape(H, W, 3).astype(np.float32),
        "layers": layers,
        "layers_capped": bool(layers >= MAX_GT_LAYERS and dr.any(active)),
    }


def T_cam_obj_all(spec: FrameSpec) -> np.ndarray:
    """(N, 4, 4) float64 poses, translation in metres: inv(T_world_cam) @ T_world_obj."""
    T_cw = np.linalg.inv(np.asarray(spec.camera.T_world_cam, dtype=np.float64))
    return np.stack([T_cw @ np.asarray(i.T_world_obj, dtype=np.float64) for i in spec.instances]).reshape(
        len(spec.instances), 4, 4
    )


def render_frame(spec: FrameSpec, threads: int | None = None, camera: str = DEFAULT_CAMERA) -> FrameRender:
    """Render one frame: Stokes in camera RGB (module docstring) + exact ground truth.

    Args:
        spec: the frame (camera, instances, shapes, lighting, render settings).
        threads: Dr.Jit LLVM worker threads for this call (None: leave as is); results do not
            depend on it.
        camera: colour space of the stored Stokes: a ``polarimetry.spectral`` camera name, or
            ``"srgb"`` for Mitsuba's raw linear sRGB (diagnostics only; violates S0 >= |S12|).

    Returns:
        FrameRender; ``extras`` holds ``timing_s`` {load, render, gt}, ``gt_layers``, ``colour_space``.
    """
    with _Threads(threads):
        t0 = time.perf_counter()
        scene = _load(spec)
        t1 = time.perf_counter()
        S = _stokes_from_film(_render_film(scene, spec), camera)
        t2 = time.perf_counter()
        gt = ground_truth(scene, spec)
        t3 = time.perf_counter()
    return FrameRender(
        stokes=S,
        visib_index=gt["visib_index"],
        amodal_masks=gt["amodal_masks"],
        depth_m=gt["depth_m"],
        normals_cam=gt["normals_cam"],
        nocs=gt["nocs"],
        T_cam_obj=T_cam_obj_all(spec),
        extras={
            "timing_s": {"load": t1 - t0, "render": t2 - t1, "gt": t3 - t2},
            "gt_layers": gt["layers"],
            "gt_layers_capped": gt["layers_capped"],
            "colour_space": camera,
        },
    )


def render_stokes_only(spec: FrameSpec, threads: int | None = None) -> np.ndarray:
    """The bare Mitsuba render of the same scene dict, nothing else (the benchmark baseline).

    Shape:
        (H, W, 15) float32: Mitsuba's own channels R, G, B, S0.R ... S3.B (linear sRGB, y-up basis).
    """
    import mitsuba as mi

    with _Threads(threads):
        scene = _load(spec)
        return np.array(
            mi.render(scene, spp=int(spec.render.spp), seed=int(spec.render.seed)), dtype=np.float32
        )


def _angle_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| modulo pi, in [0, pi/2]."""
    d = np.mod(a - b, math.pi)
    return np.minimum(d, math.pi - d)


def stokes_violation_rate(S: np.ndarray, mask: np.ndarray, tol: float) -> float:
    """Fraction of masked pixel-channels with S0 < sqrt(S1^2 + S2^2) - tol. S (3|4, H, W, C), mask (H, W)."""
    S = np.asarray(S, dtype=np.float64)
    lin = np.sqrt(S[1] ** 2 + S[2] ** 2)
    m = np.broadcast_to(np.asarray(mask, bool)[..., None], S[0].shape)
    if not m.any():
        return 0.0
    return float(((S[0] < lin - tol) & m).sum() / m.sum())


def validate_render(
    render: FrameRender,
    spec: FrameSpec,
    eta_by_instance: list[float] | dict[int, float],
    material_kind_by_instance: list[str] | dict[int, str],
    *,
    dolp_min: float = 0.05,
    dolp_strong: float = 0.15,
    tol_deg: float = 10.0,
    tol_weak_deg: float = 20.0,
    min_agree: float = 0.8,
    noise_tol: float = 1e-4,
) -> dict:
    """Physics checks of a rendered frame against its own ground truth.

    * AoLP vs GT normals on opaque objects (conductor / roughconductor / pplastic) in each pixel's
      ray frame (``polarimetry.inverse_model``): conductors must match the specular AoLP
      (azimuth + 90 deg), plastics either the diffuse (azimuth) or the specular one; counted on
      pixels with DoLP > ``dolp_min`` (of the channel-summed Stokes), within ``tol_deg``
      (``tol_weak_deg`` where DoLP < ``dolp_strong``).
    * Stokes inequality per pixel-channel on all object pixels (violation rate, tolerance
      ``noise_tol`` x S0 scale).
    * All Stokes finite, S0 >= 0, GT masks consistent (visible subset of amodal).

    Returns:
        dict: ``aolp_agree_fraction`` (over all checked pixels; NaN if none), ``aolp_checked_px``,
        ``per_instance`` {i: {kind, checked_px, agree_fraction, median_err_deg}},
        ``stokes_violation_rate``, ``finite``, ``s0_nonnegative``, ``visib_subset_amodal``, ``ok``.
    """
    S = np.asarray(render.stokes, dtype=np.float64)
    K = np.asarray(spec.camera.K, dtype=np.float64)
    vis = render.visib_index
    n = np.asarray(render.normals_cam, dtype=np.float64)
    S_sum = S.sum(-1)  # (4, H, W) channel-summed Stokes: the strongest polarisation signal
    rho = dolp(S_sum[:3], 0)
    phi = aolp(S_sum[:3], 0)
    per, agree_all, count_all = {}, 0, 0
    for i in range(len(spec.instances)):
        kind = str(material_kind_by_instance[i])
        m_obj = vis == i
        if kind not in OPAQUE_KINDS or not m_obj.any():
            continue
        inv, valid = inverse_model(n, float(eta_by_instance[i]), K, return_valid=True)
        m = m_obj & valid & (rho > dolp_min)
        err_s = _angle_diff(phi, inv.aolp_s)
        err = err_s if kind in CONDUCTOR_KINDS else np.minimum(err_s, _angle_diff(phi, inv.aolp_d))
        tol = np.where(rho < dolp_strong, math.radians(tol_weak_deg), math.radians(tol_deg))
        ok = (err <= tol) & m
        c = int(m.sum())
        per[i] = {
            "kind": kind,
            "checked_px": c,
            "agree_fraction": float(ok.sum() / c) if c else float("nan"),
            "median_err_deg": float(np.degrees(np.median(err[m]))) if c else float("nan"),
        }
        agree_all += int(ok.sum())
        count_all += c
    frac = agree_all / count_all if count_all else float("nan")
    finite = bool(np.all(np.isfinite(S)))
    s0_nonneg = bool(np.all(S[0] >= -noise_tol))
    scale = float(np.percentile(S[0][vis >= 0], 99)) if np.any(vis >= 0) else 1.0
    viol = stokes_violation_rate(S, vis >= 0, noise_tol * max(scale, 1e-12))
    subset = bool(all(np.all(render.amodal_masks[i][vis == i]) for i in range(len(spec.instances))))
    ok = finite and s0_nonneg and subset and viol <= 1e-3 and (not count_all or frac >= min_agree)
    return {
        "aolp_agree_fraction": frac,
        "aolp_checked_px": count_all,
        "per_instance": per,
        "stokes_violation_rate": viol,
        "finite": finite,
        "s0_nonnegative": s0_nonneg,
        "visib_subset_amodal": subset,
        "ok": bool(ok),
    }
