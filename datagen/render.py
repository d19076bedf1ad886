"""The renderer: FrameSpec -> FrameRender (polarised Stokes + exact pixel-centre ground truth).

The one place datagen calls Mitsuba (scene dicts: ``mitsuba_scene.py``). Variant
``llvm_ad_spectral_polarized`` with ``stokes(path)``, box reconstruction filter, seed
``spec.render.seed``; results are bitwise identical for any render thread count.

Stored Stokes (``FrameRender.stokes``, (4, H, W, 3) float32):

* per-ray frame of docs/conventions.md, "Polarisation": Mitsuba's per-ray Stokes with S2 and S3
  negated (its basis has y up);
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
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path

import numpy as np

from polarimetry import aolp, dolp, inverse_model, ray_frames
from polarimetry.spectral import DEFAULT_CAMERA, stokes_srgb_to_camera

from .fpmode import flush_subnormals
from .mitsuba_scene import INSTANCE_KEY, check_camera, require_variant, scene_dict
from .spec import FrameRender, FrameSpec

__all__ = ["render_frame", "render_stokes_only", "validate_render", "model_box_mm", "MAX_GT_LAYERS"]

STOKES_NAMES = [[f"S{i}.{c}" for c in "RGB"] for i in range(4)]
MITSUBA_TO_PROJECT_SIGN = np.array([1.0, 1.0, -1.0, -1.0], dtype=np.float32)  # S0..S3: y-up -> y-down basis
MAX_GT_LAYERS = 256  # surfaces followed along one ray for the amodal masks
OPAQUE_KINDS = {"conductor", "roughconductor", "pplastic"}
CONDUCTOR_KINDS = {"conductor", "roughconductor"}


@contextmanager
def _render_mode(threads: int | None):
    """Dr.Jit's LLVM worker count for a block (None: leave as is) and the thread mode of its workers.

    Subnormals are flushed in the calling thread too (``datagen.fpmode``): with one worker Dr.Jit runs
    kernels here, with more on its pool, so without this the bytes depended on the thread count.
    """
    import drjit as dr

    prev = None
    if threads is not None:
        if int(threads) < 1:
            raise ValueError(f"threads: must be >= 1, got {threads}")
        prev = dr.thread_count()
        dr.set_thread_count(int(threads))
    try:
        with flush_subnormals():
            yield
    finally:
        if prev is not None:
            dr.set_thread_count(prev)


def _load(spec: FrameSpec):
    import mitsuba as mi

    require_variant(spec.render.variant)
    # optimize=False: the default merges identical objects, which would fuse instances sharing a BSDF
    return mi.load_dict(scene_dict(spec), optimize=False)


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
    if camera == "srgb":
        return S
    return stokes_srgb_to_camera(S.astype(np.float64), camera).astype(np.float32)  # float64: exact to float32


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
    """Unit rays d = normalise(K^-1 (u, v, 1)) at pixel centres (``polarimetry.ray_frames``), row-major.

    Shape:
        -> (H * W, 3) float64, OpenCV camera frame.
    """
    return np.asarray(ray_frames(np.asarray(K, dtype=np.float64), height, width).d).reshape(-1, 3)


def _instance_ids(scene, n_instances: int) -> np.ndarray:
    """Registry id of each instance's loaded shape (what ``si.shape`` holds per ray), (N,) int64."""
    import drjit as dr
    import mitsuba as mi

    keys = {INSTANCE_KEY.format(i): i for i in range(n_instances)}
    ids = np.full(n_instances, -1, dtype=np.int64)
    for s in scene.shapes():
        if s.id() in keys:
            ids[keys[s.id()]] = int(np.array(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(s)))[0])
    if np.any(ids < 0):
        raise RuntimeError(f"scene lacks instance shapes {np.nonzero(ids < 0)[0].tolist()}")
    return ids


def _index_of(shape_id: np.ndarray, inst_ids: np.ndarray) -> np.ndarray:
    """Per-ray instance index (-1: miss or not an instance) from per-ray shape registry ids."""
    lut = np.full(int(max(inst_ids.max(initial=0), shape_id.max(initial=0))) + 1, -1, dtype=np.int32)
    lut[inst_ids] = np.arange(len(inst_ids), dtype=np.int32)
    return lut[shape_id]


def _cast(scene, o_w: np.ndarray, d_w: np.ndarray):
    """Preliminary intersections (no shape code in the kernel, so it is cached across scenes).

    Returns (shape registry id (0 = miss), t, prim_index, prim_uv (R, 2)) as numpy.
    """
    import drjit as dr
    import mitsuba as mi

    ray = mi.Ray3f(mi.Point3f(*o_w.T.astype(np.float32)), mi.Vector3f(*d_w.T.astype(np.float32)))
    pi = scene.ray_intersect_preliminary(ray)
    sid = dr.reinterpret_array(mi.UInt32, pi.shape)
    dr.eval(sid, pi.t, pi.prim_index, pi.prim_uv)
    sid = np.array(sid, dtype=np.int64)
    t = np.where(sid > 0, np.array(pi.t, dtype=np.float64), 0.0)
    return (
        sid,
        t,
        np.array(pi.prim_index, dtype=np.int64),
        np.array(pi.prim_uv, dtype=np.float64).reshape(2, -1).T,
    )


def _mesh_buffers(scene, n_instances: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(faces (F, 3), world vertex positions (V, 3), world vertex normals (V, 3)) of each loaded instance."""
    import mitsuba as mi

    params = mi.traverse(scene)
    out = []
    for i in range(n_instances):
        key = INSTANCE_KEY.format(i)
        F = np.array(params[f"{key}.faces"], dtype=np.int64).reshape(-1, 3)
        V = np.array(params[f"{key}.vertex_positions"], dtype=np.float64).reshape(-1, 3)
        n_key = f"{key}.vertex_normals"
        N = np.array(params[n_key], dtype=np.float64).reshape(-1, 3) if n_key in params else None
        out.append((F, V, N))
    return out


def _surface_normals(F, V, N, prim: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mitsuba's shading normal (barycentric vertex normals, b0 = 1 - u - v) and geometric normal."""
    f = F[prim]
    p0, p1, p2 = V[f[:, 0]], V[f[:, 1]], V[f[:, 2]]
    n_geo = np.cross(p1 - p0, p2 - p0)
    n_geo /= np.maximum(np.linalg.norm(n_geo, axis=1, keepdims=True), 1e-300)
    if N is None:  # no vertex normals: Mitsuba shades with the face normal
        return n_geo, n_geo
    b1, b2 = uv[:, :1], uv[:, 1:]
    n_sh = (1.0 - b1 - b2) * N[f[:, 0]] + b1 * N[f[:, 1]] + b2 * N[f[:, 2]]
    n_sh /= np.maximum(np.linalg.norm(n_sh, axis=1, keepdims=True), 1e-300)
    return n_sh, n_geo


def ground_truth(scene, spec: FrameSpec) -> dict:
    """Pixel-centre ray casts: visible index, amodal masks, depth, normals, NOCS. See module docstring.

    Only preliminary intersections run in Dr.Jit (t, shape, triangle, barycentrics); normals are
    interpolated here from the loaded meshes' own buffers exactly as Mitsuba shades (verified
    against ``scene.ray_intersect`` in the tests), so no kernel is recompiled per scene.

    Shape:
        visib_index (H, W) int32, amodal_masks (N, H, W) bool, depth_m (H, W) float32,
        normals_cam (H, W, 3) float32, nocs (H, W, 3) float32.
    """
    cam = spec.camera
    K = check_camera(cam)
    W, H, N = int(cam.width), int(cam.height), len(spec.instances)
    T_wc = np.asarray(cam.T_world_cam, dtype=np.float64)
    R_wc, o_w = T_wc[:3, :3], T_wc[:3, 3]
    d_cam = pixel_rays_cam(K, W, H)
    d_w = d_cam @ R_wc.T
    inst_ids = _instance_ids(scene, N)
    meshes = _mesh_buffers(scene, N)

    sid, t, prim, uv = _cast(scene, np.broadcast_to(o_w, d_w.shape), d_w)
    hit = sid > 0
    vis = _index_of(sid, inst_ids)
    depth = t * d_cam[:, 2]
    normals = np.zeros((W * H, 3))
    nocs = np.zeros((W * H, 3))
    p_w = o_w + t[:, None] * d_w
    for i, inst in enumerate(spec.instances):
        m = vis == i
        if not m.any():
            continue
        n_sh, n_geo = _surface_normals(*meshes[i], prim[m], uv[m])
        back = (n_geo * d_w[m]).sum(1) > 0  # back face hit: flip so the stored normal faces the camera
        normals[m] = np.where(back[:, None], -n_sh, n_sh) @ R_wc
        T_wo = np.asarray(inst.T_world_obj, dtype=np.float64)
        p_obj_mm = (p_w[m] - T_wo[:3, 3]) @ T_wo[:3, :3] * 1e3
        mn, size = model_box_mm(inst.mesh_path, inst.obj_id)
        nocs[m] = np.clip((p_obj_mm - mn) / np.where(size > 0, size, 1.0), 0.0, 1.0)

    # amodal: follow each ray through every surface behind its first hit (only rays still hitting)
    amodal = np.zeros((N, W * H), dtype=bool)
    on_obj = vis >= 0
    amodal[vis[on_obj], np.nonzero(on_obj)[0]] = True
    rays = np.nonzero(hit)[0]
    o_cur, t_cur = np.broadcast_to(o_w, d_w.shape)[rays], t[rays]
    layers, capped = 1, False
    while N and rays.size:
        if layers >= MAX_GT_LAYERS:
            capped = True
            break
        # restart just past the last hit: 10 um + 1e-6 relative clears float32 self-intersection
        o_cur = o_cur + (t_cur + 1e-5 + 1e-6 * t_cur)[:, None] * d_w[rays]
        sid, t_cur, _, _ = _cast(scene, o_cur, d_w[rays])
        idx = _index_of(sid, inst_ids)
        m = idx >= 0
        amodal[idx[m], rays[m]] = True
        keep = sid > 0
        rays, o_cur, t_cur = rays[keep], o_cur[keep], t_cur[keep]
        layers += 1
    return {
        "visib_index": vis.reshape(H, W).astype(np.int32),
        "amodal_masks": amodal.reshape(N, H, W),
        "depth_m": depth.reshape(H, W).astype(np.float32),
        "normals_cam": normals.reshape(H, W, 3).astype(np.float32),
        "nocs": nocs.reshape(H, W, 3).astype(np.float32),
        "layers": layers,
        "layers_capped": capped,
    }


def T_cam_obj_all(spec: FrameSpec) -> np.ndarray:
    """(N, 4, 4) float64 poses, translation in metres: inv(T_world_cam) @ T_world_obj."""
    T_cw = np.linalg.inv(np.asarray(spec.camera.T_world_cam, dtype=np.float64))
    out = np.zeros((len(spec.instances), 4, 4))
    for i, inst in enumerate(spec.instances):
        out[i] = T_cw @ np.asarray(inst.T_world_obj, dtype=np.float64)
    return out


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
    with _render_mode(threads):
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

    with _render_mode(threads):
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
    per, agree_all, count_all, inv_by_eta = {}, 0, 0, {}
    for i in range(len(spec.instances)):
        kind = str(material_kind_by_instance[i])
        m_obj = vis == i
        if kind not in OPAQUE_KINDS or not m_obj.any():
            continue
        eta = float(eta_by_instance[i])
        if eta not in inv_by_eta:  # the AoLP depends on the normal only; one call per distinct eta
            inv_by_eta[eta] = inverse_model(n, eta, K, return_valid=True)
        inv, valid = inv_by_eta[eta]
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
    scale = max(float(np.percentile(S[0][vis >= 0], 99)) if np.any(vis >= 0) else 1.0, 1e-12)
    s0_nonneg = bool(np.all(S[0] >= -noise_tol * scale))
    viol = stokes_violation_rate(S, vis >= 0, noise_tol * scale)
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
