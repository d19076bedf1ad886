"""Store one rendered frame in the dataset layout (``layout.py``) and describe it in a per-frame record.

``write_frame`` writes every per-frame file (rgb, pol, raw, depth, mask, mask_visib, normal, nocs),
each atomically, then a small JSON *record* (seed, BOP gt / gt_info / camera entries, sha256 of
every file) as a hidden fragment ``{split}/{scene:06d}/.records/{im_id:06d}.json``. The record is
written last, so its presence means the frame is complete; workers never write the same file and
``manifest.py`` assembles the BOP scene JSONs and ``dataset.json`` from the records.

Layout additions owned here (hidden, not part of the BOP layout): ``RECORDS_DIR`` and
``record_path``. Everything a file holds is a pure function of (FrameSpec, FrameRender, camera
model): no timestamps, so the same inputs give the same bytes.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from . import layout
from .spec import FrameRender, FrameSpec

RECORDS_DIR = ".records"
DEPTH_UINT16_MAX = 65535
SENSOR_NOISE_STREAM = 0x5E5  # spawn key of the sensor-noise generator under the frame seed
STATUS_OK = "ok"
STATUS_FAILED = "failed"


Frame = tuple[str, int, int]  # one frame of a plan: (split, scene_id, im_id)


def record_path(root: str | Path, split: str, scene_id: int, im_id: int) -> Path:
    """The hidden per-frame record written after all of a frame's files."""
    return layout.scene_dir(root, split, scene_id) / RECORDS_DIR / f"{int(im_id):06d}.json"


def sensor_rng(frame_seed: int) -> np.random.Generator:
    """The sensor-noise generator of a frame: a child of the frame's seed, independent of the scene draws."""
    return np.random.default_rng(np.random.SeedSequence(int(frame_seed), spawn_key=(SENSOR_NOISE_STREAM,)))


# --------------------------------------------------------------------------------------------- depth


def encode_depth(depth_m: np.ndarray, depth_scale: float = layout.DEFAULT_DEPTH_SCALE):
    """Metres -> BOP uint16 (value x depth_scale = mm). No hit, non-finite and out-of-range depths -> 0.

    Depths beyond 65535 x depth_scale mm (6553.5 mm at 0.1) cannot be stored: they become 0 ("no
    measurement", as BOP and depth sensors do) and are counted so the record can flag them.

    Shape:
        depth_m (H, W) -> (uint16 (H, W), n_out_of_range int)
    """
    d = np.asarray(depth_m, dtype=np.float64)
    q = np.round(d * 1000.0 / float(depth_scale))
    valid = np.isfinite(q) & (q > 0)
    over = valid & (q > DEPTH_UINT16_MAX)
    q = np.where(valid & ~over, q, 0.0)
    return q.astype(np.uint16), int(over.sum())


# ------------------------------------------------------------------------------------------ gt_info


def bop_bbox(xs: np.ndarray, ys: np.ndarray) -> list[int]:
    """BOP's 2D box of pixel coordinates: (x_min, y_min, x_max - x_min, y_max - y_min); (-1,)*4 if empty."""
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    x0, y0, x1, y1 = int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())
    return [x0, y0, x1 - x0, y1 - y0]


@functools.lru_cache(maxsize=16)
def _mesh_arrays(mesh_path: str) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    mesh = trimesh.load(mesh_path, process=False, force="mesh")
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def silhouette_outside_image(
    mesh_path: str, T_cam_obj_m: np.ndarray, K: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel centres of BOP's 3x canvas *outside* the image covered by the model's projection.

    BOP counts ``px_count_all`` and ``bbox_obj`` on a canvas three times the image size (the image
    in its middle) so truncated objects keep their full silhouette. The renderer gives the in-image
    part; this rasterises the rest: a pixel centre (u, v) is covered when it lies inside a projected
    triangle (the same test a pixel-centre ray cast makes). Triangles with a vertex behind the camera
    are skipped (objects lie in front of it).

    Shape:
        -> (us (M,), vs (M,)) int64 image coordinates, u in [-W, 2W), v in [-H, 2H), not in the image
    """
    verts_mm, faces = _mesh_arrays(mesh_path)
    T = np.asarray(T_cam_obj_m, dtype=np.float64)
    p_cam = verts_mm * 1e-3 @ T[:3, :3].T + T[:3, 3]
    z = p_cam[:, 2]
    if np.any(z[faces].min(axis=1) <= 0):
        faces = faces[z[faces].min(axis=1) > 0]
    uvw = p_cam @ np.asarray(K, dtype=np.float64).T
    uv = uvw[:, :2] / uvw[:, 2:3]
    tri = uv[faces]  # (F, 3, 2)
    lo = np.ceil(tri.min(axis=1)).astype(np.int64)
    hi = np.floor(tri.max(axis=1)).astype(np.int64)
    lo = np.maximum(lo, [-width, -height])
    hi = np.minimum(hi, [2 * width - 1, 2 * height - 1])
    outside = ~((lo[:, 0] >= 0) & (lo[:, 1] >= 0) & (hi[:, 0] < width) & (hi[:, 1] < height))
    keep = outside & np.all(hi >= lo, axis=1)
    tri, lo, hi = tri[keep], lo[keep], hi[keep]
    canvas = np.zeros((3 * height, 3 * width), dtype=bool)
    span = hi - lo + 1
    small = np.all(span <= 8, axis=1)
    # small triangles vectorised over an 8x8 offset grid, large ones one at a time
    if small.any():
        oy, ox = np.mgrid[0:8, 0:8]
        us = lo[small, 0, None] + ox.reshape(1, -1)
        vs = lo[small, 1, None] + oy.reshape(1, -1)
        ok = (us <= hi[small, 0, None]) & (vs <= hi[small, 1, None])
        ok &= _inside_triangles(tri[small], us, vs)
        canvas[vs[ok] + height, us[ok] + width] = True
    for t, (u0, v0), (u1, v1) in zip(tri[~small], lo[~small], hi[~small]):
        vs, us = np.mgrid[v0 : v1 + 1, u0 : u1 + 1]
        ok = _inside_triangles(t[None], us.reshape(1, -1), vs.reshape(1, -1))[0]
        canvas[vs.reshape(-1)[ok] + height, us.reshape(-1)[ok] + width] = True
    canvas[height : 2 * height, width : 2 * width] = False
    vv, uu = np.nonzero(canvas)
    return uu - width, vv - height


def _inside_triangles(tri: np.ndarray, us: np.ndarray, vs: np.ndarray) -> np.ndarray:
    """Point-in-triangle (either winding, edges inclusive) for tri (T, 3, 2) and points (T, P)."""
    a, b, c = tri[:, 0, None, :], tri[:, 1, None, :], tri[:, 2, None, :]

    def edge(p, q):
        return (q[..., 0] - p[..., 0]) * (vs - p[..., 1]) - (q[..., 1] - p[..., 1]) * (us - p[..., 0])

    e0, e1, e2 = edge(a, b), edge(b, c), edge(c, a)
    return ((e0 >= 0) & (e1 >= 0) & (e2 >= 0)) | ((e0 <= 0) & (e1 <= 0) & (e2 <= 0))


def gt_info_entry(
    amodal_mask: np.ndarray,
    visib_mask: np.ndarray,
    depth_valid: np.ndarray,
    outside_uv: tuple[np.ndarray, np.ndarray] | None = None,
) -> dict:
    """One BOP scene_gt_info entry, computed as bop_toolkit's calc_gt_info does.

    ``px_count_all`` and ``bbox_obj`` include the truncated part (``outside_uv``, pixel centres of
    the 3x canvas outside the image); ``px_count_valid`` counts the in-image silhouette pixels with
    a stored depth; both boxes are -1 when nothing is visible.

    Shape:
        amodal_mask, visib_mask, depth_valid (H, W) bool -> dict
    """
    vs_a, us_a = np.nonzero(amodal_mask)
    if outside_uv is not None and len(outside_uv[0]):
        us_a = np.concatenate([us_a, outside_uv[0]])
        vs_a = np.concatenate([vs_a, outside_uv[1]])
    px_all = len(us_a)
    vs_v, us_v = np.nonzero(visib_mask)
    px_visib = len(us_v)
    return {
        "bbox_obj": bop_bbox(us_a, vs_a) if px_visib > 0 else [-1, -1, -1, -1],
        "bbox_visib": bop_bbox(us_v, vs_v),
        "px_count_all": int(px_all),
        "px_count_valid": int(np.count_nonzero(amodal_mask & depth_valid)),
        "px_count_visib": int(px_visib),
        "visib_fract": float(px_visib / px_all) if px_all > 0 else 0.0,
    }


def scene_camera_entry(spec: FrameSpec, depth_scale: float = layout.DEFAULT_DEPTH_SCALE) -> dict:
    """BOP scene_camera entry: cam_K (row-major), depth_scale, image size, world->camera pose in mm."""
    cam = spec.camera
    T_cam_world = np.linalg.inv(np.asarray(cam.T_world_cam, dtype=np.float64))
    return {
        "cam_K": [float(x) for x in np.asarray(cam.K, dtype=np.float64).reshape(-1)],
        "depth_scale": float(depth_scale),
        "width": int(cam.width),
        "height": int(cam.height),
        "cam_R_w2c": [float(x) for x in T_cam_world[:3, :3].reshape(-1)],
        "cam_t_w2c": [float(x) * 1000.0 for x in T_cam_world[:3, 3]],
    }


# ------------------------------------------------------------------------------------------- writer


def _check_render(spec: FrameSpec, render: FrameRender) -> None:
    """Shapes against the spec's camera and instance count; finite floats (names the field and frame)."""
    H, W, N = spec.camera.height, spec.camera.width, len(spec.instances)
    expected = {
        "stokes": [(3, H, W, 3), (4, H, W, 3)],
        "visib_index": [(H, W)],
        "depth_m": [(H, W)],
        "normals_cam": [(H, W, 3)],
        "nocs": [(H, W, 3)],
        "amodal_masks": [(N, H, W)],
        "T_cam_obj": [(N, 4, 4)],
    }
    where = f"frame {spec.scene_id}/{spec.im_id}"
    for name, shapes in expected.items():
        a = np.asarray(getattr(render, name))
        if a.shape not in shapes:
            raise ValueError(
                f"FrameRender.{name}: shape {a.shape}, expected {' or '.join(map(str, shapes))} ({where})"
            )
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise ValueError(f"FrameRender.{name}: non-finite values ({where})")


def write_frame(
    root: str | Path,
    split: str,
    spec: FrameSpec,
    render: FrameRender,
    objects_info: dict[int, dict],
    sensor_camera=None,
    *,
    validation: dict | None = None,
    depth_scale: float = layout.DEFAULT_DEPTH_SCALE,
    write_record: bool = True,
) -> dict:
    """Write all files of one frame, then its record; return the record.

    Args:
        root: dataset folder.
        split: split name (``train``, ``test``, ...).
        spec: the frame's FrameSpec (camera, instances, seed).
        render: its FrameRender.
        objects_info: ``{obj_id: objects.json entry}``; every instance's obj_id must be in it.
        sensor_camera: a ``polarimetry.sensor.CameraModel``; when given, ``raw/`` holds its mosaic,
            with noise drawn from ``sensor_rng(spec.seed)``.
        validation: render-check statistics to keep in the record (JSON-able).
        write_record: False leaves the record to the caller (it must still be written last).

    Returns:
        the record: split, scene_id, im_id, seed, status, camera (scene_camera entry), gt
        (scene_gt entries), gt_info, files {path relative to root: sha256}, depth_out_of_range_px,
        validation.

    Shape:
        render.stokes (4, H, W, 3); masks (N, H, W) for N = len(spec.instances).
    """
    from polarimetry.io import write_png, write_stokes_exr, write_vector_exr
    from polarimetry.vis import tonemap_srgb8

    _check_render(spec, render)
    for inst in spec.instances:
        if int(inst.obj_id) not in objects_info:
            raise ValueError(f"instance obj_id {inst.obj_id} is not in models/objects.json")
    root = Path(root)
    sid, iid = int(spec.scene_id), int(spec.im_id)
    stokes = np.asarray(render.stokes, dtype=np.float32)
    files: dict[str, Path] = {}

    def out(kind: str) -> Path:
        p = layout.frame_path(root, split, sid, kind, iid)
        files[p.relative_to(root).as_posix()] = p
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    write_png(out("rgb"), tonemap_srgb8(stokes[0]))
    write_stokes_exr(out("pol"), stokes)
    if sensor_camera is not None:
        from polarimetry.sensor import simulate_sensor

        raw = simulate_sensor(stokes, sensor_camera, sensor_rng(spec.seed))
        write_png(out("raw"), np.asarray(raw, dtype=np.uint16))
    depth_u16, n_over = encode_depth(render.depth_m, depth_scale)
    write_png(out("depth"), depth_u16)
    write_vector_exr(out("normal"), np.asarray(render.normals_cam, dtype=np.float32))
    write_vector_exr(out("nocs"), np.asarray(render.nocs, dtype=np.float32))

    K = np.asarray(spec.camera.K, dtype=np.float64)
    W, H = int(spec.camera.width), int(spec.camera.height)
    visib_index = np.asarray(render.visib_index)
    depth_valid = depth_u16 > 0
    gts, gt_infos = [], []
    for gt_id, inst in enumerate(spec.instances):
        amodal = np.asarray(render.amodal_masks[gt_id], dtype=bool)
        visib = visib_index == gt_id
        for kind, m in (("mask", amodal), ("mask_visib", visib)):
            p = layout.instance_path(root, split, sid, kind, iid, gt_id)
            p.parent.mkdir(parents=True, exist_ok=True)
            write_png(p, np.where(m, 255, 0).astype(np.uint8))
            files[p.relative_to(root).as_posix()] = p
        T = np.asarray(render.T_cam_obj[gt_id], dtype=np.float64)
        touches_border = amodal[0].any() or amodal[-1].any() or amodal[:, 0].any() or amodal[:, -1].any()
        outside = silhouette_outside_image(inst.mesh_path, T, K, W, H) if touches_border else None
        gts.append(layout.gt_to_bop(T, inst.obj_id))
        gt_infos.append(gt_info_entry(amodal, visib, depth_valid, outside))

    record = {
        "split": split,
        "scene_id": sid,
        "im_id": iid,
        "seed": int(spec.seed),
        "status": STATUS_OK,
        "camera": scene_camera_entry(spec, depth_scale),
        "gt": gts,
        "gt_info": gt_infos,
        "files": {rel: layout.sha256_file(p) for rel, p in sorted(files.items())},
        "depth_out_of_range_px": n_over,
        "validation": validation,
    }
    if write_record:
        save_record(root, record)
    return record


def failed_record(split: str, scene_id: int, im_id: int, seed: int | None, error: str) -> dict:
    """The record of a frame that could not be made (e.g. objects could not be placed): no files."""
    return {
        "split": split,
        "scene_id": int(scene_id),
        "im_id": int(im_id),
        "seed": None if seed is None else int(seed),
        "status": STATUS_FAILED,
        "error": error,
        "files": {},
    }


def save_record(root: str | Path, record: dict) -> Path:
    p = record_path(root, record["split"], record["scene_id"], record["im_id"])
    layout.write_json(p, record)
    return p


def load_record(root: str | Path, split: str, scene_id: int, im_id: int) -> dict | None:
    """The frame's record, or None when it is missing or unreadable (the frame is then redone)."""
    p = record_path(root, split, scene_id, im_id)
    if not p.is_file():
        return None
    try:
        rec = layout.read_json(p)
    except ValueError:
        return None
    keys_ok = isinstance(rec, dict) and {"split", "scene_id", "im_id", "status", "files"} <= rec.keys()
    same_frame = keys_ok and (rec["split"], rec["scene_id"], rec["im_id"]) == (split, scene_id, im_id)
    return rec if same_frame else None


def verify_record(root: str | Path, record: dict) -> list[str]:
    """Paths (relative to root) of the record's files that are missing or whose sha256 differs."""
    root = Path(root)
    bad = []
    for rel, digest in record["files"].items():
        p = root / rel
        if not p.is_file() or layout.sha256_file(p) != digest:
            bad.append(rel)
    return bad
