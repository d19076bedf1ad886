"""Scene sampling: a validated config + (split, scene_id, im_id) -> a fully resolved ``FrameSpec``.

BOP's notion of a scene: one object layout seen from several cameras. Scene-level draws (instance
counts, materials, stable poses and positions, distractors, table, walls, environment map, lights)
come from generators seeded by (dataset seed, split, scene_id); frame-level draws (camera, and the
envmap yaw when ``rotate_per_frame``) from (dataset seed, split, scene_id, im_id). Each part has its
own stream, so e.g. adding a light does not move the objects. No global random state is used:
``sample_frame`` is a pure function of its arguments.

World frame: z up, metres, the table top at z = ``support.height``. ``T_world_obj`` holds a
rotation and a translation in metres; the renderer scales the mm meshes by 1e-3.
"""

from __future__ import annotations

import hashlib
import math
import zlib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import ConvexHull

from . import layout
from .config import ConfigError, SceneConfig, camera_intrinsics
from .envmaps import direction, make_environment, make_lights, yaw_matrix
from .materials import material_bsdf, material_info
from .spec import CameraSpec, FrameSpec, InstanceSpec, LightingSpec, RenderSpec, ShapeSpec


class SamplingError(RuntimeError):
    """A frame that cannot be sampled (objects do not fit, the camera sees nothing)."""


# ------------------------------------------------------------------------------------ seeding


def _code(text: str) -> int:
    return zlib.crc32(text.encode())


def _seq(
    dataset_seed: int, split: str, scene_id: int, im_id: int | None, purpose: str
) -> np.random.SeedSequence:
    # im_id None (scene level) and im_id k (frame level) never share entropy: k + 1 >= 1 > 0
    frame = 0 if im_id is None else int(im_id) + 1
    return np.random.SeedSequence([int(dataset_seed), _code(split), int(scene_id), frame, _code(purpose)])


def frame_rng(dataset_seed: int, scene_id: int, im_id: int, split: str = "") -> np.random.Generator:
    """The generator of one frame's draws (the camera): SeedSequence([seed, split, scene, im, 'camera'])."""
    return np.random.Generator(np.random.PCG64(_seq(dataset_seed, split, scene_id, im_id, "camera")))


def scene_rng(dataset_seed: int, split: str, scene_id: int, purpose: str) -> np.random.Generator:
    """The generator of one scene-level stream (``purpose``: objects, distractors, background, lighting)."""
    return np.random.Generator(np.random.PCG64(_seq(dataset_seed, split, scene_id, None, purpose)))


def frame_seeds(dataset_seed: int, split: str, scene_id: int, im_id: int) -> tuple[int, int]:
    """(frame seed, Mitsuba sampler seed), both uint32, derived from (seed, split, scene, im)."""
    frame = int(_seq(dataset_seed, split, scene_id, im_id, "frame").generate_state(1)[0])
    mitsuba = int(_seq(dataset_seed, split, scene_id, im_id, "mitsuba").generate_state(1)[0])
    return frame, mitsuba


def plan_frames(cfg: SceneConfig) -> list[tuple[str, int, int]]:
    """Every (split, scene_id, im_id) of the dataset, splits in config order, ids from 0."""
    return [
        (split, s, i)
        for split, sc in cfg.dataset.splits.items()
        for s in range(sc.scenes)
        for i in range(sc.frames_per_scene)
    ]


# ------------------------------------------------------------------------------------- objects


def prepare_objects(cfg: SceneConfig) -> dict:
    """{obj_id: ObjectModel} for the config's objects (built-ins built, meshes loaded to mm).

    User meshes go through ``datagen.assets.model_from_mesh``, which moves their bounding-box centre
    to the origin: that centred frame is the object frame of the ground truth (and of ``symmetry``).
    """
    from .assets import build_builtin, load_mesh_file, model_from_mesh, stable_poses

    out = {}
    for i, o in enumerate(cfg.objects):
        if o.mesh is None:
            model = build_builtin(o.name)
        else:
            try:
                mesh = load_mesh_file(o.mesh, o.unit)
            except (OSError, ValueError) as e:
                raise ConfigError(str(e), f"objects[{i}].mesh") from None
            # winding fixed, normals split at creases, bounding-box centre moved to the origin
            model = model_from_mesh(o.name, mesh, prior_eta=float(o.prior_eta))
        sym = (
            model.symmetries
            if o.symmetry is None
            else {
                k: v
                for k, v in (
                    ("symmetries_discrete", o.symmetry.symmetries_discrete),
                    ("symmetries_continuous", o.symmetry.symmetries_continuous),
                )
                if v
            }
        )
        model = replace(
            model,
            name=o.name,
            symmetries=sym,
            prior_eta=float(o.prior_eta),
            transparent=bool(o.transparent),
            default_material=o.material.preset,
        )
        # resting poses take seconds per object: compute once here; the attribute pickles along to
        # spawned workers (ObjectModel has no field for it)
        model._rest_poses = stable_poses(model.mesh_mm)
        out[o.obj_id] = model
    return out


def object_materials(cfg: SceneConfig) -> dict[int, dict]:
    """{obj_id: objects.json material dict} (the material's distribution: type, preset, ranges)."""
    return {o.obj_id: material_info(o.material, f"objects[{i}].material") for i, o in enumerate(cfg.objects)}


@dataclass
class _Body:
    """Collision geometry of one rigid shape, in metres, in its own frame."""

    bvh: object  # fcl.BVHModel
    hull_v: np.ndarray  # (H, 3) convex hull vertices
    hull_eq: np.ndarray  # (F, 4) hull facets: n.x + d <= 0 inside
    centre: np.ndarray  # (3,) bounding-box centre
    radius: float  # bounding sphere radius about centre


_BODY_CACHE: dict[str, _Body] = {}


def _body(mesh_m: trimesh.Trimesh) -> _Body:
    h = hashlib.sha256(np.ascontiguousarray(mesh_m.vertices, np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh_m.faces, np.int64).tobytes())
    key = h.hexdigest()
    if key not in _BODY_CACHE:
        v = np.asarray(mesh_m.vertices, np.float64)
        hull = ConvexHull(v)
        lo, hi = v.min(0), v.max(0)
        c = (lo + hi) / 2
        _BODY_CACHE[key] = _Body(
            trimesh.collision.mesh_to_BVH(mesh_m),
            v[hull.vertices],
            hull.equations,
            c,
            float(np.linalg.norm(v - c, axis=1).max()),
        )
    return _BODY_CACHE[key]


def _solid_m(model) -> trimesh.Trimesh:
    solid = model.solid_mm()
    return trimesh.Trimesh(np.asarray(solid.vertices) * 1e-3, np.asarray(solid.faces), process=False)


# ----------------------------------------------------------------------------------- placement


@dataclass
class _Placed:
    body: _Body
    T: np.ndarray  # (4, 4) world <- shape, metres
    fcl_obj: object
    label: str


def _fcl_object(body: _Body, T: np.ndarray):
    import fcl

    return fcl.CollisionObject(body.bvh, fcl.Transform(T[:3, :3], T[:3, 3]))


def _overlaps(a: _Placed, body: _Body, T: np.ndarray, fcl_obj, gap: float) -> bool:
    import fcl

    ca, cb = a.T[:3, :3] @ a.body.centre + a.T[:3, 3], T[:3, :3] @ body.centre + T[:3, 3]
    if np.linalg.norm(ca - cb) > a.body.radius + body.radius + gap:
        return False
    # one inside the other (mesh-mesh tests only see crossing surfaces): centre inside the other's hull
    for (bx, Tx), c in (((a.body, a.T), cb), ((body, T), ca)):
        local = Tx[:3, :3].T @ (c - Tx[:3, 3])
        if np.all(bx.hull_eq[:, :3] @ local + bx.hull_eq[:, 3] <= 0):
            return True
    if fcl.collide(a.fcl_obj, fcl_obj, fcl.CollisionRequest(), fcl.CollisionResult()) > 0:
        return True
    return gap > 0 and fcl.distance(a.fcl_obj, fcl_obj, fcl.DistanceRequest(), fcl.DistanceResult()) < gap


def _try_place(body, rotations, probs, placed, cfg: SceneConfig, rng, label) -> _Placed | None:
    """Draw (stable pose, yaw, position) until the shape fits; None after ``placement.max_tries``."""
    ax, ay = cfg.placement.area
    z0 = cfg.support.height
    for _ in range(cfg.placement.max_tries):
        k = int(rng.choice(len(probs), p=probs)) if len(probs) > 1 else 0
        yaw = rng.uniform(0.0, 360.0)
        R = yaw_matrix(yaw)[:3, :3] @ rotations[k]
        v = body.hull_v @ R.T
        lo, hi = v.min(0), v.max(0)
        half = (hi - lo) / 2
        if half[0] > ax / 2 or half[1] > ay / 2:
            continue
        x = rng.uniform(-ax / 2 + half[0], ax / 2 - half[0])
        y = rng.uniform(-ay / 2 + half[1], ay / 2 - half[1])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = [x - (lo[0] + hi[0]) / 2, y - (lo[1] + hi[1]) / 2, z0 - lo[2]]
        obj = _fcl_object(body, T)
        if not any(_overlaps(p, body, T, obj, cfg.placement.min_gap) for p in placed):
            return _Placed(body, T, obj, label)
    return None


def _instances(cfg: SceneConfig, rng: np.random.Generator) -> list[int]:
    """Indices into cfg.objects, one per instance (config order); at least one instance."""
    counts = [int(rng.integers(o.count[0], o.count[1] + 1)) for o in cfg.objects]
    if sum(counts) == 0:
        candidates = [i for i, o in enumerate(cfg.objects) if o.count[1] >= 1]
        counts[candidates[int(rng.integers(len(candidates)))]] = 1
    return [i for i, n in enumerate(counts) for _ in range(n)]


def _place_objects(cfg: SceneConfig, objects: dict, rng: np.random.Generator) -> list[tuple[int, _Placed]]:
    """Non-intersecting resting poses for the scene's instances: [(object index, placed)], config order."""
    from .assets import stable_poses

    order = _instances(cfg, rng)
    geo = {}
    for i in sorted(set(order)):
        o = cfg.objects[i]
        model = objects[o.obj_id]
        T_rest, probs = getattr(model, "_rest_poses", None) or stable_poses(model.mesh_mm)
        geo[i] = (_body(_solid_m(model)), T_rest[:, :3, :3], probs / probs.sum())
    # big footprints first: they are the hardest to fit
    seq = sorted(range(len(order)), key=lambda k: -geo[order[k]][0].radius)
    best_failed: list[int] | None = None
    for _ in range(cfg.placement.max_layouts):
        placed: dict[int, _Placed] = {}
        failed = []
        for k in seq:
            i = order[k]
            body, rots, probs = geo[i]
            p = _try_place(body, rots, probs, list(placed.values()), cfg, rng, cfg.objects[i].name)
            if p is None:
                failed.append(k)
            else:
                placed[k] = p
        if not failed:
            return [(order[k], placed[k]) for k in range(len(order))]
        if best_failed is None or len(failed) < len(best_failed):
            best_failed = failed
    names: dict[str, int] = {}
    for k in best_failed:
        o = cfg.objects[order[k]]
        key = f"{o.name} (obj_id {o.obj_id}, objects[{order[k]}])"
        names[key] = names.get(key, 0) + 1
    raise SamplingError(
        f"could not place {len(best_failed)} of {len(order)} objects without intersection in the "
        f"{cfg.placement.area[0]} x {cfg.placement.area[1]} m placement area after "
        f"{cfg.placement.max_layouts} layouts x {cfg.placement.max_tries} tries: "
        + ", ".join(f"{n} x {key}" for key, n in names.items())
        + "; enlarge placement.area or lower the objects' count"
    )


def _primitive(kind: str, size: float, rng: np.random.Generator) -> tuple[trimesh.Trimesh, list[np.ndarray]]:
    """A primitive resting on z = 0 (metres) + its Mitsuba parts' local to_world matrices."""

    def S(sx, sy, sz, tz=0.0):  # noqa: N802 - scale then lift
        return np.diag([sx, sy, sz, 1.0]) + np.array(
            [[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, tz], [0, 0, 0, 0]]
        )

    if kind == "sphere":
        r = size / 2
        return trimesh.creation.icosphere(subdivisions=2, radius=r).apply_translation([0, 0, r]), [
            S(r, r, r, r)
        ]
    if kind == "box":
        e = np.array([size, size * rng.uniform(0.4, 1.0), size * rng.uniform(0.4, 1.0)])
        return trimesh.creation.box(extents=e).apply_translation([0, 0, e[2] / 2]), [S(*(e / 2), e[2] / 2)]
    r, h = size / 2 * rng.uniform(0.4, 1.0), size * rng.uniform(0.4, 1.0)
    mesh = trimesh.creation.cylinder(radius=r, height=h, sections=32).apply_translation([0, 0, h / 2])
    return mesh, [S(r, r, h), S(r, r, 1.0, h)]  # open tube (Mitsuba 'cylinder') + top cap ('disk')


_MITSUBA_PARTS = {"sphere": ["sphere"], "box": ["cube"], "cylinder": ["cylinder", "disk"]}


def _place_distractors(cfg: SceneConfig, placed: list[_Placed], rng: np.random.Generator) -> list[ShapeSpec]:
    """Distractor primitives; ones that do not fit are dropped (they are not annotated)."""
    d = cfg.distractors
    shapes = []
    for n in range(int(rng.integers(d.count[0], d.count[1] + 1))):
        kind = d.shapes[int(rng.integers(len(d.shapes)))]
        mesh, parts = _primitive(kind, float(rng.uniform(*d.size)), rng)
        preset = d.materials[int(rng.integers(len(d.materials)))]
        bsdf, _ = material_bsdf({"preset": preset}, rng, f"distractors.materials[{preset}]")
        body = _body(mesh)
        p = _try_place(body, np.eye(3)[None], np.ones(1), placed, cfg, rng, f"distractor {n}")
        if p is None:
            continue
        placed.append(p)
        for mtype, local in zip(_MITSUBA_PARTS[kind], parts):
            shapes.append(
                ShapeSpec(
                    {"type": mtype, "to_world": (p.T @ local).tolist(), "bsdf": bsdf},
                    name=f"distractor_{n}_{kind}",
                )
            )
    return shapes


def _background(cfg: SceneConfig, rng: np.random.Generator) -> tuple[list[ShapeSpec], list[tuple]]:
    """Table + walls: shape specs and the walls' (outward unit normal, distance) for the camera check."""
    shapes, walls = [], []
    z0 = cfg.support.height
    if cfg.support.enabled:
        bsdf, _ = material_bsdf(cfg.support.material, rng, "support.material")
        T = np.diag([cfg.support.size[0] / 2, cfg.support.size[1] / 2, 1.0, 1.0])
        T[2, 3] = z0
        shapes.append(ShapeSpec({"type": "rectangle", "to_world": T.tolist(), "bsdf": bsdf}, name="support"))
    b = cfg.background
    n_walls = int(rng.integers(b.walls[0], b.walls[1] + 1))
    if n_walls:
        base = rng.uniform(0.0, 360.0)
        sides = rng.permutation(4)[:n_walls]
        D, Hw = float(rng.uniform(*b.distance)), float(rng.uniform(*b.height))
        for s in sorted(int(x) for x in sides):
            psi = np.radians(base + 90.0 * s)
            o = np.array([np.cos(psi), np.sin(psi), 0.0])  # outward
            t = np.array([-np.sin(psi), np.cos(psi), 0.0])
            T = np.eye(4)
            # local x -> -t, y -> +z, normal z -> -o (facing the table), proper rotation
            T[:3, 0], T[:3, 1], T[:3, 2] = -t * D, np.array([0, 0, 1.0]) * Hw / 2, -o
            T[:3, 3] = o * D + np.array([0, 0, z0 + Hw / 2])
            preset = b.materials[int(rng.integers(len(b.materials)))]
            bsdf, _ = material_bsdf({"preset": preset}, rng, "background.materials")
            shapes.append(
                ShapeSpec({"type": "rectangle", "to_world": T.tolist(), "bsdf": bsdf}, name=f"wall_{s}")
            )
            walls.append((o, D))
    return shapes, walls


# -------------------------------------------------------------------------------------- camera


def look_at(position: np.ndarray, target: np.ndarray, roll_deg: float = 0.0) -> np.ndarray:
    """T_world_cam with OpenCV axes (x right, y down, z forward), world up +z, then ``roll_deg``.

    Shape: -> (4, 4) float64.
    """
    f = np.asarray(target, np.float64) - np.asarray(position, np.float64)
    f /= np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    if np.linalg.norm(r) < 1e-9:
        raise ValueError("look_at: viewing direction parallel to world up")
    r /= np.linalg.norm(r)
    down = np.cross(f, r)
    c, s = np.cos(np.radians(roll_deg)), np.sin(np.radians(roll_deg))
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = c * r + s * down, -s * r + c * down, f
    T[:3, 3] = position
    return T


def project(
    K: np.ndarray, T_world_cam: np.ndarray, points_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates and z-depth of world points. Shape: (N, 3) -> uv (N, 2), z (N,)."""
    p = (np.asarray(points_world) - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (p @ K.T)[:, :2] / z[:, None]
    return uv, z


def _sample_camera(cfg: SceneConfig, centres, diameters, target0, walls, rng, where: str) -> CameraSpec:
    c = cfg.camera
    K, W, H = camera_intrinsics(c)
    n_need = max(1, math.ceil(c.visible_fraction * len(centres) - 1e-9))
    reasons = {"below the table": 0, "outside the walls": 0, "objects not in view": 0}
    for _ in range(c.max_tries):
        target = target0 + rng.uniform(-c.look_at_jitter, c.look_at_jitter, 3)
        dist, el = rng.uniform(*c.distance), rng.uniform(*c.elevation)
        az, roll = rng.uniform(*c.azimuth), rng.uniform(*c.roll)
        pos = target + dist * direction(az, el)
        if cfg.support.enabled and pos[2] <= cfg.support.height + 1e-3:
            reasons["below the table"] += 1
            continue
        if any(D - o @ pos < 0.05 for o, D in walls):
            reasons["outside the walls"] += 1
            continue
        T = look_at(pos, target, roll)
        uv, z = project(K, T, centres)
        m = c.margin_px
        ok = (z > 1e-3) & (uv[:, 0] >= -0.5 + m) & (uv[:, 0] <= W - 0.5 - m)
        ok &= (uv[:, 1] >= -0.5 + m) & (uv[:, 1] <= H - 0.5 - m)
        ok &= K[0, 0] * diameters / np.maximum(z, 1e-9) >= c.min_object_px
        if ok.sum() >= n_need:
            return CameraSpec(K=K, width=W, height=H, T_world_cam=T)
        reasons["objects not in view"] += 1
    raise SamplingError(
        f"camera sees no object: {c.max_tries} camera draws for {where} put fewer than {n_need} of "
        f"{len(centres)} object centres inside the {W}x{H} image at >= {c.min_object_px} px "
        f"({', '.join(f'{k}: {v}' for k, v in reasons.items())}); check camera.distance {list(c.distance)}, "
        f"camera.elevation {list(c.elevation)} and camera.visible_fraction"
    )


# --------------------------------------------------------------------------------------- frame


def sample_frame(
    cfg: SceneConfig, objects: dict, models_dir: str | Path, split: str, scene_id: int, im_id: int
) -> FrameSpec:
    """The ``FrameSpec`` of frame (split, scene_id, im_id); deterministic in its arguments.

    ``objects``: ``prepare_objects(cfg)``; ``models_dir``: the dataset's ``models/`` folder (the
    instances' ``mesh_path`` point at its ``obj_XXXXXX.ply``). Raises ``SamplingError`` when the
    objects cannot be placed or no camera draw sees them.
    """
    seed = cfg.dataset.seed
    if split not in cfg.dataset.splits:
        raise ValueError(f"split {split!r} not in the config (dataset.splits: {list(cfg.dataset.splits)})")
    where = f"{split} scene {scene_id} frame {im_id}"
    rng_obj = scene_rng(seed, split, scene_id, "objects")
    placed = _place_objects(cfg, objects, rng_obj)
    rng_mat = scene_rng(seed, split, scene_id, "materials")
    instances, centres, diameters = [], [], []
    for i, p in placed:
        o = cfg.objects[i]
        bsdf, _ = material_bsdf(o.material, rng_mat, f"objects[{i}].material")
        mesh_path = Path(models_dir) / layout.model_path("", o.obj_id).name
        instances.append(
            InstanceSpec(obj_id=o.obj_id, mesh_path=str(mesh_path), T_world_obj=p.T.copy(), bsdf=bsdf)
        )
        centres.append(p.T[:3, :3] @ p.body.centre + p.T[:3, 3])
        diameters.append(2.0 * p.body.radius)
    centres, diameters = np.array(centres), np.array(diameters)
    shapes = _place_distractors(cfg, [p for _, p in placed], scene_rng(seed, split, scene_id, "distractors"))
    bg_shapes, walls = _background(cfg, scene_rng(seed, split, scene_id, "background"))
    target0 = centres.mean(axis=0)

    rng_light = scene_rng(seed, split, scene_id, "lighting")
    lighting = LightingSpec(emitters=make_lights(cfg.lighting.lights, target0, rng_light))
    rng_cam = frame_rng(seed, scene_id, im_id, split)
    if cfg.lighting.envmap is not None:
        env = make_environment(cfg.lighting.envmap, scene_rng(seed, split, scene_id, "envmap"))
        T_env = env.T_world_env
        if cfg.lighting.envmap.rotate_per_frame:
            T_env = yaw_matrix(rng_cam.uniform(*cfg.lighting.envmap.rotation))
        lighting.envmap, lighting.envmap_scale, lighting.T_world_env = env.radiance, env.scale, T_env
    camera = _sample_camera(cfg, centres, diameters, target0, walls, rng_cam, where)

    frame_seed, mitsuba_seed = frame_seeds(seed, split, scene_id, im_id)
    r = cfg.render
    return FrameSpec(
        scene_id=int(scene_id),
        im_id=int(im_id),
        camera=camera,
        instances=instances,
        shapes=bg_shapes + shapes,
        lighting=lighting,
        render=RenderSpec(variant=r.variant, spp=r.spp, max_depth=r.max_depth, seed=mitsuba_seed),
        seed=frame_seed,
    )
