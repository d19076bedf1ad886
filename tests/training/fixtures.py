"""A tiny, physically consistent polar6d dataset written without Mitsuba (for training-side tests).

Two procedural objects (obj 1: a 60x40x30 mm box, discrete symmetries; obj 2: a cylinder r 20 mm,
h 50 mm, continuous symmetry about z + a flip), ray-cast exactly at pixel centres with trimesh
(masks, depth, shading normals = the PLY's vertex normals interpolated at the hit, NOCS), and
linear Stokes synthesised from those normals with the physical model: a diffuse surface with
Lambert shading S0 = albedo (0.3 + 0.7 cos theta), DoLP and AoLP from
``polarimetry.inverse_model`` (rho_d, aolp_d, eta = the object's prior_eta); unpolarised grey
background. Files go through the real writers (``datagen.assets.write_models``,
``datagen.writer.write_frame``) and layout; scene JSONs and camera.json are assembled from the
frame records by ``datagen.manifest``, dataset.json here (several splits can be written into one root).

    make_tiny_dataset(root, n_frames=3, width=64, height=48, seed=0, split="train", with_raw=False,
                      poses=None)

Frame ``n_frames - 1`` puts the cylinder mostly behind the box (low visible fraction). ``poses``
replaces the random layouts: per frame a list of (obj_id, T_cam_obj (4, 4), metres).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from datagen import layout
from datagen.assets import ObjectModel, model_from_mesh, write_models
from datagen.manifest import write_camera_json, write_scene_jsons
from datagen.spec import CameraSpec, FrameRender, FrameSpec, InstanceSpec, LightingSpec, RenderSpec
from datagen.writer import write_frame
from polarimetry import inverse_model, ray_frames

OBJ_BOX, OBJ_CYL = 1, 2
ALBEDO = {OBJ_BOX: (0.8, 0.5, 0.3), OBJ_CYL: (0.3, 0.6, 0.9)}
PRIOR_ETA = {OBJ_BOX: 1.5, OBJ_CYL: 1.35}
BACKGROUND_S0 = 0.2


def _rot(axis: str, deg: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(
        np.deg2rad(deg), {"x": [1, 0, 0], "y": [0, 1, 0], "z": [0, 0, 1]}[axis]
    )


def tiny_models() -> dict[int, ObjectModel]:
    """The two models (mm, bounding-box centred, vertex normals split at creases, so each flat face
    shades with its face normal), subdivided to a few hundred vertices (point-matching sets)."""
    box = trimesh.creation.box(extents=(60.0, 40.0, 30.0))
    cyl = trimesh.creation.cylinder(radius=20.0, height=50.0, sections=24)
    out = {}
    for oid, name, m in ((OBJ_BOX, "tiny_box", box), (OBJ_CYL, "tiny_cylinder", cyl)):
        v, f = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, max_edge=8.0)
        mesh = trimesh.Trimesh(v, f, process=True)
        out[oid] = model_from_mesh(name, mesh, prior_eta=PRIOR_ETA[oid], symmetries=_symmetries(oid))
    return out


def tiny_meshes_mm() -> dict[int, trimesh.Trimesh]:
    """The render meshes of ``tiny_models`` (what models/ stores and the ray caster hits)."""
    return {oid: m.mesh_mm for oid, m in tiny_models().items()}


def _symmetries(oid: int) -> dict:
    if oid == OBJ_BOX:
        return {"symmetries_discrete": [_rot(a, 180).reshape(-1).tolist() for a in "xyz"]}
    return {
        "symmetries_discrete": [_rot("x", 180).reshape(-1).tolist()],
        "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
    }


def _write_models(root: Path, models: dict[int, ObjectModel]) -> None:
    """models/ through the generator's writer (PLY mm + normals, models_info.json, objects.json)."""
    materials = {oid: {"type": "dielectric", "albedo": list(ALBEDO[oid])} for oid in models}
    write_models(root, models, materials)


def _poses(rng: np.random.Generator, n_frames: int) -> list[list[tuple[int, np.ndarray]]]:
    """Per frame: [(obj_id, T_cam_obj metres)], box and cylinder side by side; the last frame occludes."""
    frames = []
    for f in range(n_frames):
        insts = []
        last = f == n_frames - 1 and n_frames > 1
        for oid in (OBJ_BOX, OBJ_CYL):
            R = trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]
            if last:  # the cylinder straight behind the box: only a sliver of it shows
                t = np.array([0.0, 0.0, 0.45]) if oid == OBJ_BOX else np.array([0.012, 0.004, 0.65])
            else:
                x = (-0.045 if oid == OBJ_BOX else 0.045) + rng.uniform(-0.005, 0.005)
                t = np.array([x, rng.uniform(-0.015, 0.015), rng.uniform(0.5, 0.6)])
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, t
            insts.append((oid, T))
        frames.append(insts)
    return frames


def _ray_cast(meshes_mm, insts, K, width, height):
    """First hits of the pixel-centre rays: per-pixel instance index, depth, normal, NOCS; amodal masks."""
    fr = ray_frames(K, height, width)
    d = fr.d.reshape(-1, 3)
    origins = np.zeros_like(d)
    n_px = d.shape[0]
    best_t = np.full(n_px, np.inf)
    index = np.full(n_px, -1, np.int32)
    normal = np.zeros((n_px, 3))
    nocs = np.zeros((n_px, 3))
    amodal = np.zeros((len(insts), n_px), bool)
    for k, (oid, T) in enumerate(insts):
        m = meshes_mm[oid]
        cam = trimesh.Trimesh(m.vertices * 1e-3 @ T[:3, :3].T + T[:3, 3], m.faces, process=False)
        # only the rays through the projected bounding box of the object can hit it (speed)
        uvw = cam.vertices @ np.asarray(K).T
        uv = uvw[:, :2] / uvw[:, 2:]
        u_px, v_px = np.meshgrid(np.arange(width), np.arange(height))
        near = (u_px >= uv[:, 0].min() - 1) & (u_px <= uv[:, 0].max() + 1)
        near &= (v_px >= uv[:, 1].min() - 1) & (v_px <= uv[:, 1].max() + 1)
        cand = np.flatnonzero(near.reshape(-1))
        tri, ray_c, loc = cam.ray.intersects_id(
            origins[cand], d[cand], multiple_hits=False, return_locations=True
        )
        ray = cand[ray_c]
        amodal[k, ray] = True
        dist = np.linalg.norm(loc, axis=1)
        closer = dist < best_t[ray]
        ray, tri, loc, dist = ray[closer], tri[closer], loc[closer], dist[closer]
        best_t[ray], index[ray] = dist, k
        # shading normal: the PLY's vertex normals interpolated barycentrically (what a renderer uses)
        bary = trimesh.triangles.points_to_barycentric(cam.triangles[tri], loc)
        vn = np.asarray(m.vertex_normals)[m.faces[tri]] @ T[:3, :3].T  # (n, 3 corners, 3)
        n = (bary[:, :, None] * vn).sum(1)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        n = np.where(((n * d[ray]).sum(1) > 0)[:, None], -n, n)  # face the camera
        normal[ray] = n
        p_obj_mm = (loc - T[:3, 3]) @ T[:3, :3] * 1e3
        lo, hi = m.bounds
        nocs[ray] = np.clip((p_obj_mm - lo) / (hi - lo), 0.0, 1.0)
    depth = np.where(index >= 0, best_t * d[:, 2], 0.0)
    shp = (height, width)
    return (
        index.reshape(shp),
        depth.reshape(shp).astype(np.float32),
        normal.reshape(*shp, 3).astype(np.float32),
        nocs.reshape(*shp, 3).astype(np.float32),
        amodal.reshape(len(insts), *shp),
    )


def synth_stokes(index, normals, insts, K) -> np.ndarray:
    """Diffuse polarised Stokes (4, H, W, 3) from the true normals with the physical model (module doc)."""
    H, W = index.shape
    S = np.zeros((4, H, W, 3), np.float32)
    S[0] = BACKGROUND_S0
    eta = np.full((H, W), 1.5)
    for k, (oid, _) in enumerate(insts):
        eta[index == k] = PRIOR_ETA[oid]
    im, ok = inverse_model(normals.astype(np.float64), eta, K, return_valid=True)
    cos_t = np.clip(-(normals * ray_frames(K, H, W).d).sum(-1), 0.0, 1.0)
    for k, (oid, _) in enumerate(insts):
        sel = index == k
        s0 = (0.3 + 0.7 * cos_t)[..., None] * np.asarray(ALBEDO[oid])
        rho = np.where(ok, im.rho_d, 0.0)[..., None]
        phi = im.aolp_d[..., None]
        S[0][sel] = s0[sel]
        S[1][sel] = (s0 * rho * np.cos(2 * phi))[sel]
        S[2][sel] = (s0 * rho * np.sin(2 * phi))[sel]
    return S


def tiny_K(width: int, height: int) -> np.ndarray:
    f = 2.4 * width  # ~24 deg horizontal field of view: objects cover 10-30 px at 64 px width
    return np.array([[f, 0.0, 0.5 * (width - 1) + 0.7], [0.0, f, 0.5 * (height - 1) - 0.4], [0.0, 0.0, 1.0]])


def make_tiny_dataset(
    root: str | Path,
    n_frames: int = 3,
    width: int = 64,
    height: int = 48,
    seed: int = 0,
    split: str = "train",
    with_raw: bool = False,
    poses: list[list[tuple[int, np.ndarray]]] | None = None,
) -> Path:
    """Write the tiny dataset (module docstring) into ``root`` (created); returns ``root``.

    ``with_raw`` adds ``raw/`` mosaics of the IMX250MYR preset (sensor camera in dataset.json);
    width and height must then be multiples of 4.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    models = tiny_models()
    meshes = {oid: m.mesh_mm for oid, m in models.items()}
    _write_models(root, models)
    objects_info = layout.read_objects(root)
    K = tiny_K(width, height)
    sensor = None
    if with_raw:
        from polarimetry.sensor import CAMERA_PRESETS

        sensor = CAMERA_PRESETS["IMX250MYR"]
    records = []
    for im_id, insts in enumerate(_poses(rng, n_frames) if poses is None else poses):
        index, depth, normals, nocs, amodal = _ray_cast(meshes, insts, K, width, height)
        S = synth_stokes(index, normals, insts, K)
        spec = FrameSpec(
            scene_id=0,
            im_id=im_id,
            camera=CameraSpec(K=K, width=width, height=height, T_world_cam=np.eye(4)),
            instances=[
                InstanceSpec(obj_id=oid, mesh_path=str(layout.model_path(root, oid)), T_world_obj=T, bsdf={})
                for oid, T in insts
            ],
            shapes=[],
            lighting=LightingSpec(),
            render=RenderSpec(),
            seed=seed * 1000 + im_id,
        )
        render = FrameRender(
            stokes=S,
            visib_index=index,
            amodal_masks=amodal,
            depth_m=depth,
            normals_cam=normals,
            nocs=nocs,
            T_cam_obj=np.stack([T for _, T in insts]),
        )
        records.append(write_frame(root, split, spec, render, objects_info, sensor_camera=sensor))
    write_scene_jsons(root, records)  # the generator's own assembly of the BOP scene JSONs
    if records:
        write_camera_json(root, records[0]["camera"])
    # merge with an existing manifest, so several splits can be written into one root
    manifest = layout.read_json(root / layout.MANIFEST) if (root / layout.MANIFEST).is_file() else {}
    keep = [f for f in manifest.get("frames", []) if f["split"] != split]
    manifest["frames"] = keep + [
        {k: r[k] for k in ("split", "scene_id", "im_id", "seed", "status", "files")} for r in records
    ]
    if sensor is not None:
        manifest["sensor_camera"] = sensor.to_dict()
    layout.write_json(root / layout.MANIFEST, manifest)
    return root


def gt_detections(root: str | Path, split: str = "train", score: float = 1.0) -> list[dict]:
    """BOP detections of every scene of a split: each GT instance with visible pixels, its visible box."""
    out = []
    for sid in layout.list_scenes(root, split):
        info, gts = layout.read_scene_gt_info(root, split, sid), layout.read_scene_gt(root, split, sid)
        for im, lst in info.items():
            for k, g in enumerate(lst):
                if g["px_count_visib"] > 0:
                    det = {"scene_id": sid, "image_id": im, "category_id": gts[im][k]["obj_id"]}
                    out.append({**det, "bbox": g["bbox_visib"], "score": score})
    return out


def record_states_after_each_step(loop, model) -> list[dict]:
    """Wrap ``loop.train_step`` (a ``Trainer`` or ``Finetuner``) so that after each real step a copy
    of ``model``'s state is appended to the returned list."""
    after: list[dict] = []
    step = loop.train_step

    def recording(*a, **k):
        out = step(*a, **k)
        after.append({n: v.detach().clone() for n, v in model.state_dict().items()})
        return out

    loop.train_step = recording
    return after
