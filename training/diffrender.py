"""Differentiable renderer for self-supervision (S2P3): object pose -> silhouette and normal map per crop.

How it works (docs/diffrender.md has the derivation and the measurements):

* Mitsuba 3 in ``llvm_ad_rgb`` (``cuda_ad_rgb`` for CUDA tensors) ray casts one static scene per
  object: the mesh in its own frame (mm), built once. Each crop's rays are moved into the object frame
  by its pose (o = -R^T t, d = R^T K^-1 (u, v, 1)), so no vertex buffer or acceleration structure
  changes between calls and every crop of a batch is cast in the same launch. Nothing polarised is
  rendered: the polarisation the normals imply comes from ``polarimetry.inverse_model``, the function
  the rest of the project uses (``training.selfsup.physics_dop``).
* Normals: one ray per pixel centre. The hit triangle's intersection is recomputed in Dr.Jit with
  the pose attached (Moller-Trumbore), so the interpolated vertex normal n_cam = R n_obj(b1, b2)
  carries the interior gradient: the rotation of the normal and the hit point sliding over the
  triangle. Back faces are negated as in ``datagen.render.ground_truth`` (docs/conventions.md).
* Silhouette: the coverage of each pixel (box filter) is a Monte Carlo estimate from ``spp`` jittered
  rays. Its derivative is an integral over the silhouette's boundary (Li et al. 2018, "Differentiable
  Monte Carlo ray tracing through edge sampling"): the mesh edges whose two faces turn opposite ways to
  the camera (and open edges) are sampled by projected length; a sample counts where a probe ray just
  outside the edge misses (so edges hidden behind, or lying in front of, other surfaces drop out),
  and its image point x(pose), projected in Dr.Jit with the pose attached, adds
  n_out . (x - detach(x)) * length to its pixel's coverage: zero in value, the boundary term in
  gradient.
* torch <-> Dr.Jit through ``drjit.wrap(source="torch", target="drjit")``: the pose enters Dr.Jit with
  its gradient and the normals and edge points come back with theirs. A backward needs no Mitsuba
  state, so it is right for any earlier ``render`` call and under any active variant.

Mitsuba has one active variant per process and switching costs about 0.3 s, so ``render`` activates
this renderer's variant only when another one is active and does not switch back.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

__all__ = ["DiffRenderer", "CropRender", "VARIANT_CPU", "VARIANT_CUDA", "facing_normals"]
__all__ += ["activate_variant", "positions_key", "static_scene", "cast_rays", "silhouette_edges"]

VARIANT_CPU = "llvm_ad_rgb"
VARIANT_CUDA = "cuda_ad_rgb"
NEAR_MM = 1e-2  # edges closer to the camera plane than this are not sampled
EDGE_EPS_PX = 1e-2  # an edge sample's occlusion probe sits this far outside it


class CropRender(NamedTuple):
    """What ``DiffRenderer.render`` returns for a batch of B crops of H x W pixels.

    mask: (B, H, W) pixel coverage in [0, 1] (MC estimate, ``spp`` samples), differentiable through
        the silhouette.
    normals_cam: (B, H, W, 3) unit camera-frame normals at the pixel centres, facing the camera,
        0 where the centre ray misses; differentiable in the interior.
    hit: (B, H, W) bool, the pixel-centre ray hits the object.
    interior: (B, H, W) bool, hit and all 8 neighbours hit: pixels fully inside the silhouette, the
        ones a physics loss should use.
    """

    mask: torch.Tensor
    normals_cam: torch.Tensor
    hit: torch.Tensor
    interior: torch.Tensor


def facing_normals(n_geo, n_shading, d):
    """Shading normals of ray hits turned to face the ray (negated on back faces), as the dataset's normal
    maps (``datagen.render.ground_truth``). n_geo: geometric normals; n_shading: interpolated vertex
    normals; d: ray directions (Dr.Jit 3-vectors, e.g. ``si.n``, ``si.sh_frame.n``, ``ray.d``)."""
    import drjit as dr

    return dr.select(dr.dot(n_geo, d) > 0, -n_shading, n_shading)


def _mat_vec(m, x):
    """M x for M given as 9 row-major entries (Dr.Jit arrays) and x a 3-vector. -> 3 arrays."""
    return [m[3 * i] * x[0] + m[3 * i + 1] * x[1] + m[3 * i + 2] * x[2] for i in range(3)]


def _mat_t_vec(m, x):
    """M^T x for M given as 9 row-major entries (Dr.Jit arrays) and x a 3-vector. -> 3 arrays."""
    return [m[j] * x[0] + m[3 + j] * x[1] + m[6 + j] * x[2] for j in range(3)]


def _area_weighted_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals of a triangle mesh (for meshes given without normals). (V, 3)."""
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 x area
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def activate_variant(variant: str):
    """Mitsuba with ``variant`` active (switched only when another one is); RuntimeError when this
    build lacks it. Returns the ``mitsuba`` module."""
    import mitsuba as mi

    if mi.variant() != variant:
        if variant not in mi.variants():
            raise RuntimeError(f"Mitsuba lacks the {variant} variant (has {mi.variants()})")
        mi.set_variant(variant)
    return mi


def positions_key(params, prefix: str) -> str:
    """The vertex buffer's name: ``vertex_positions`` in Mitsuba 3.9, ``positions`` after it."""
    for name in ("vertex_positions", "positions"):
        if prefix + name in params:
            return prefix + name
    raise RuntimeError(f"Mitsuba mesh exposes no vertex positions (keys: {list(params.keys())})")


def static_scene(vertices_mm: np.ndarray, faces: np.ndarray, normals: np.ndarray, variant: str = VARIANT_CPU):
    """A Mitsuba scene holding only the mesh, in its own frame, for ray casting. -> (mi, scene, mesh)."""
    mi = activate_variant(variant)
    mesh = mi.Mesh("object", len(vertices_mm), len(faces), has_vertex_normals=True)
    p = mi.traverse(mesh)
    p[positions_key(p, "")] = mi.Float(np.asarray(vertices_mm, np.float32).ravel())
    p["faces"] = mi.UInt32(np.asarray(faces, np.uint32).ravel())
    p["vertex_normals"] = mi.Float(np.asarray(normals, np.float32).ravel())
    p.update()
    return mi, mi.load_dict({"type": "scene", "object": mesh}), mesh


def cast_rays(scene, o_obj: np.ndarray, d_obj: np.ndarray, variant: str = VARIANT_CPU):
    """Ray cast a ``static_scene`` (no gradient), for callers that need hits and normals only.

    o_obj, d_obj: (N, 3) ray origins (mm) and unit directions in the object frame; variant: the one
    the scene was built in.
    -> hit (N,) bool, object-frame normals (N, 3) float32 facing the ray (``facing_normals``), 0 on misses.
    """
    mi = activate_variant(variant)
    o, d = np.asarray(o_obj, np.float32), np.asarray(d_obj, np.float32)
    ray = mi.Ray3f(mi.Point3f(*o.T), mi.Vector3f(*d.T))
    si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=True)
    n = facing_normals(si.n, si.sh_frame.n, ray.d)
    hit = np.asarray(si.is_valid()).astype(bool)
    n_obj = np.stack([np.asarray(n.x), np.asarray(n.y), np.asarray(n.z)], -1).astype(np.float32)
    n_obj[~hit] = 0.0
    return hit, n_obj


def silhouette_edges(v: np.ndarray, f: np.ndarray):
    """The mesh's edges for silhouette sampling, on vertices welded by position (seams of split vertices
    are not open edges). -> (ends (E, 2) vertex ids, third (E,) the other vertex of the first adjacent
    face (it marks the edge's inner side), faces (E, 2) adjacent face ids, always (E,) bool: open or
    non-manifold edges, candidates from every view)."""
    scale = max(float(np.ptp(v, axis=0).max()), 1e-12)
    _, weld = np.unique(np.round(v / (scale * 1e-6)).astype(np.int64), axis=0, return_inverse=True)
    rep = np.zeros(weld.max() + 1, dtype=np.int64)
    rep[weld] = np.arange(len(v))  # one original vertex per welded position
    fw = weld.reshape(-1)[f]
    keep = (fw[:, 0] != fw[:, 1]) & (fw[:, 1] != fw[:, 2]) & (fw[:, 2] != fw[:, 0])
    face_ids = np.nonzero(keep)[0]
    ends = np.concatenate([fw[keep][:, [0, 1]], fw[keep][:, [1, 2]], fw[keep][:, [2, 0]]])
    third_of = np.concatenate([fw[keep][:, 2], fw[keep][:, 0], fw[keep][:, 1]])
    owner = np.tile(face_ids, 3)
    ends.sort(axis=1)
    key, inv, count = np.unique(ends, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    order = np.argsort(inv, kind="stable")
    first = np.searchsorted(inv[order], np.arange(len(key)))
    f1 = owner[order[first]]
    f2 = np.where(count >= 2, owner[order[np.minimum(first + 1, len(order) - 1)]], f1)
    return rep[key], rep[third_of[order[first]]], np.stack([f1, f2], 1), count != 2


class DiffRenderer:
    """Silhouettes and camera-frame normal maps of one object at B poses, differentiable in the pose.

    Built once per object; ``render`` takes a batch of poses and crop intrinsics (module docstring).

    Args:
        vertices_mm: (V, 3) model vertices, object frame, mm.
        faces: (F, 3) triangle vertex indices.
        vertex_normals: (V, 3) model vertex normals (the PLY's, as the dataset's normal maps use);
            None: area-weighted normals of the faces.
        spp: coverage rays per pixel of the mask (its noise).
        spp_grad: silhouette-edge samples of the mask's gradient, spp_grad * (H + W) per crop (default
            spp): a contour half as long as the crop's perimeter gets 2 spp_grad samples per pixel.
        device: "cpu" (``llvm_ad_rgb``) or a CUDA device (``cuda_ad_rgb``); the tensors given to
            ``render`` must live there.

    Example:
        >>> r = DiffRenderer(v_mm, faces)                                  # doctest: +SKIP
        >>> out = r.render(R_cam_obj, t_cam_obj_mm, K_crop, (64, 64))      # doctest: +SKIP
        >>> loss = (out.mask - mask_target).abs().mean()                   # doctest: +SKIP
    """

    def __init__(
        self,
        vertices_mm,
        faces,
        vertex_normals=None,
        *,
        spp: int = 4,
        spp_grad: int | None = None,
        device: str | torch.device = "cpu",
    ):
        v = np.asarray(vertices_mm, dtype=np.float64)
        f = np.asarray(faces)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3 or not np.all(np.isfinite(v)):
            raise ValueError(f"vertices_mm: expected finite (V, 3) with V >= 3, got shape {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) < 1 or f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"faces: expected (F, 3) indices into {len(v)} vertices, got shape {f.shape}")
        n = _area_weighted_normals(v, f) if vertex_normals is None else np.asarray(vertex_normals, float)
        if n.shape != v.shape or not np.all(np.isfinite(n)):
            raise ValueError(f"vertex_normals: expected finite {v.shape}, got shape {n.shape}")
        if int(spp) < 1 or (spp_grad is not None and int(spp_grad) < 1):
            raise ValueError(f"spp, spp_grad: must be >= 1, got {spp}, {spp_grad}")
        self.device = torch.device(device)
        self.variant = VARIANT_CUDA if self.device.type == "cuda" else VARIANT_CPU
        self.spp, self.spp_grad = int(spp), int(spp_grad or spp)
        self._calls = 0
        self._mi, self._scene, self._mesh = static_scene(v, f, n, self.variant)
        ends, third, adj, always = silhouette_edges(v, f)
        as_t = lambda a, dt=torch.float32: torch.as_tensor(a, dtype=dt, device=self.device)  # noqa: E731
        self._v = as_t(v)  # (V, 3) mm
        self._edge_ends = as_t(np.column_stack([ends, third]), torch.long)  # (E, 3): a, b, inner side
        self._edge_faces = as_t(adj, torch.long)  # (E, 2)
        self._edge_always = as_t(always, torch.bool)  # (E,)
        self._face_p0 = as_t(v[f[:, 0]])  # (F, 3): a point of each face plane
        self._face_n = as_t(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]))  # (F, 3)
        self._wrapped = None

    # -- Dr.Jit side (wrapped) --------------------------------------------------------------------
    def _trace_dr(self, R_pix, t_pix, R, t, K, K_inv, seeds, hw, spp, edge_crop, edge_R, edge_t, edge_p,
                  edge_n):  # fmt: skip
        """The ray casts and the attached geometry of a batch of B crops of hw = (H, W) pixels.

        The gradient enters through the pose of each pixel, R_pix (B H W, 9) and t_pix (B H W, 3), and
        of each edge sample, edge_R (S, 9) and edge_t (S, 3): copies of the crop's pose made by torch,
        so the sum of a crop's per-pixel gradients is torch's, in a fixed order. (The adjoint of a
        gather of the crop's pose would be Dr.Jit's atomic scatter-add, which sums in thread order:
        gradients, and every fine-tuning after them, would differ run to run on > 1 thread.)
        R (B, 3, 3) and t (B, 3) are the detached poses of the coverage rays; K, K_inv (B, 3, 3); seeds
        (B,) of the coverage rays; edge samples: edge_crop (S,) their crop, edge_p (S, 3) object-frame
        points (mm), edge_n (S, 2) outward image normals.
        -> centre hit (B H W,), normals_cam (B H W, 3), coverage (B H W,), edge image points (S, 2),
        edge probe hit (S,)."""
        import drjit as dr

        mi = self._mi
        H, W = hw
        B = dr.width(t.array) // 3

        def entries(tensor, crop, ks, n=9):  # entries ks of each element's crop
            return [dr.gather(mi.Float, tensor.array, crop * n + k) for k in ks]

        def rows(tensor, n):  # the n entries of each element's own row (one-to-one: a copy in the adjoint)
            j = dr.arange(mi.UInt32, dr.width(tensor.array) // n)
            return [dr.gather(mi.Float, tensor.array, j * n + k) for k in range(n)]

        def rays(Rg, tg, crop, u, v):  # pixel (u, v) -> object-frame ray: o = -R^T t, d = R^T K^-1 uv1
            a, b, c, d, e = entries(K_inv, crop, (0, 1, 2, 4, 5))
            o = -mi.Vector3f(*_mat_t_vec(Rg, tg))
            return o, mi.Vector3f(*_mat_t_vec(Rg, (a * u + b * v + c, d * v + e, 1.0)))

        def pixel_rays(n_per_pixel):  # every pixel of every crop, n_per_pixel rays each
            i = dr.arange(mi.UInt32, B * H * W * n_per_pixel)
            crop, pix = i // (H * W * n_per_pixel), (i // n_per_pixel) % (H * W)
            return i, crop, mi.Float(pix % W), mi.Float(pix // W)

        # pixel centres: the hit triangle, then its intersection again with the pose attached
        _, crop, u, v = pixel_rays(1)
        Rg = rows(R_pix, 9)
        o, d = rays(Rg, rows(t_pix, 3), crop, u, v)
        pi = self._scene.ray_intersect_preliminary(mi.Ray3f(dr.detach(o), dr.detach(d)))
        hit = pi.is_valid()
        fi = self._mesh.face_indices(pi.prim_index, hit)
        p0, p1, p2 = (self._mesh.vertex_position(fi[k], hit) for k in range(3))
        n0, n1, n2 = (self._mesh.vertex_normal(fi[k], hit) for k in range(3))
        e1, e2 = p1 - p0, p2 - p0
        pv = dr.cross(d, e2)
        inv_det = dr.rcp(dr.dot(e1, pv))
        tv = o - p0
        b1 = dr.dot(tv, pv) * inv_det
        b2 = dr.dot(d, dr.cross(tv, e1)) * inv_det
        n_obj = facing_normals(dr.cross(e1, e2), dr.normalize(n0 * (1 - b1 - b2) + n1 * b1 + n2 * b2), d)
        n_cam = dr.select(hit, mi.Vector3f(*_mat_vec(Rg, n_obj)), 0.0)

        as_f = lambda m: dr.select(m, mi.Float(1.0), mi.Float(0.0))  # noqa: E731
        # coverage: spp jittered rays per pixel (box filter), seeded per crop
        i, crop, u, v = pixel_rays(spp)
        seed = dr.gather(mi.UInt64, mi.UInt64(seeds.array), crop)
        rng = mi.PCG32(dr.width(i), initstate=seed, initseq=mi.UInt64(i))
        o, d = rays(entries(R, crop, range(9)), entries(t, crop, range(3), 3), crop,
                    u + rng.next_float32() - 0.5, v + rng.next_float32() - 0.5)  # fmt: skip
        coverage = dr.block_sum(as_f(self._scene.ray_test(mi.Ray3f(dr.detach(o), dr.detach(d)))), spp) / spp

        # edge samples: x = pi(K (R p + t)) with the pose attached; the probe EDGE_EPS_PX outside x
        # misses where the edge is the visible silhouette, and hits where something nearer or behind
        # covers both sides (the coverage does not change)
        ecrop = mi.UInt32(edge_crop.array)
        Rg, tg = rows(edge_R, 9), rows(edge_t, 3)
        p = dr.unravel(mi.Vector3f, edge_p.array)
        xc = [r + t_i for r, t_i in zip(_mat_vec(Rg, p), tg, strict=True)]
        fx, sk, cx, fy, cy = entries(K, ecrop, (0, 1, 2, 4, 5))
        iz = dr.rcp(xc[2])
        eu, ev = (fx * xc[0] + sk * xc[1]) * iz + cx, fy * xc[1] * iz + cy
        n = dr.unravel(mi.Vector2f, edge_n.array)
        o, d = rays(dr.detach(Rg), dr.detach(tg), ecrop, dr.detach(eu) + EDGE_EPS_PX * n.x,
                    dr.detach(ev) + EDGE_EPS_PX * n.y)  # fmt: skip
        out = (
            as_f(hit),
            mi.TensorXf(dr.ravel(n_cam), shape=(dr.width(n_cam), 3)),
            coverage,
            mi.TensorXf(dr.ravel(mi.Vector2f(eu, ev)), shape=(dr.width(eu), 2)),
            as_f(self._scene.ray_test(mi.Ray3f(dr.detach(o), dr.detach(d)))),
        )
        dr.eval(*out)  # one launch for every output, not one per conversion to torch
        return out

    # -- torch side -------------------------------------------------------------------------------
    def _edge_samples(self, R, t, K, hw, n_per_crop, gens):
        """Silhouette-edge samples of each crop (no gradient): object-frame points, the edge's outward
        image normal (away from its faces), the contour length each stands for (px) and whether the
        sample lies on one of the crop's own edges (False: a padding sample of a crop with none).

        Shape: R (B, 3, 3), t (B, 3), K (B, 3, 3) -> p_obj (B, S, 3), n_out (B, S, 2), length (B, 1),
        valid (B, S) bool.
        """
        H, W = hw
        B, dev, S = R.shape[0], R.device, n_per_crop
        c_obj = -(R.transpose(1, 2) @ t[..., None])[..., 0]  # (B, 3) camera centre in the object frame
        facing = ((self._face_p0[None] - c_obj[:, None]) * self._face_n[None]).sum(-1) < 0  # (B, F)
        flip = facing[:, self._edge_faces[:, 0]] != facing[:, self._edge_faces[:, 1]]
        # contour generators and open edges, flattened over the batch: a few % of the edges
        b, e = (self._edge_always[None] | flip).nonzero(as_tuple=True)
        p_cam = self._v[None] @ R.transpose(1, 2) + t[:, None]  # (B, V, 3)
        z = p_cam[..., 2]
        x_v = (p_cam @ K.transpose(1, 2))[..., :2] / z.clamp_min(NEAR_MM)[..., None]  # (B, V, 2)
        lo, hi = x_v.new_tensor([-0.5, -0.5]), x_v.new_tensor([W - 0.5, H - 0.5])
        ia, ib, ic = self._edge_ends[e].unbind(-1)
        xa, xb = x_v[b, ia], x_v[b, ib]  # (C, 2)
        dx = xb - xa
        off_crop = ((xa < lo) & (xb < lo)).any(-1) | ((xa > hi) & (xb > hi)).any(-1)
        ok = (z[b, ia] > NEAR_MM) & (z[b, ib] > NEAR_MM) & ~off_crop
        length = torch.hypot(dx[:, 0], dx[:, 1]) * ok
        n_out = torch.stack([dx[:, 1], -dx[:, 0]], -1) / length.clamp_min(1e-12)[:, None]
        n_out = torch.where(((x_v[b, ic] - xa) * n_out).sum(-1, keepdim=True) > 0, -n_out, n_out)
        # stratified samples by length, crop by crop along one cumulative sum
        per_crop = torch.zeros(B, dtype=length.dtype, device=dev).index_add_(0, b, length)  # (B,)
        cdf = torch.cat([length.new_zeros(1), length.cumsum(0)])  # (C + 1,)
        start = torch.cat([per_crop.new_zeros(1), per_crop.cumsum(0)[:-1]])
        jitter = torch.stack([torch.rand(S, generator=g) for g in gens]).to(dev)
        u = (torch.arange(S, device=dev, dtype=R.dtype) + jitter) / S  # (B, S) stratified in [0, 1)
        target = start[:, None] + u * per_crop[:, None]
        k = (torch.searchsorted(cdf, target.reshape(-1), right=True) - 1).clamp(0, max(len(e) - 1, 0))
        if len(e) == 0:  # nothing to sample anywhere: one zero-length dummy edge
            b, ia, ib = b.new_full((1,), -1), ia.new_zeros(1), ib.new_zeros(1)
            length, cdf, n_out = length.new_zeros(1), cdf.new_zeros(2), n_out.new_zeros(1, 2)
        lk = length[k]
        s = ((target.reshape(-1) - cdf[k]) / lk.clamp_min(1e-12)).clamp(0, 1)[:, None]
        pa, pb = self._v[ia[k]], self._v[ib[k]]
        p_obj = (pa + s * (pb - pa)).reshape(B, S, 3)
        own = b[k].reshape(B, S) == torch.arange(B, device=dev)[:, None]  # False for an empty crop's samples
        return p_obj, n_out[k].reshape(B, S, 2), (per_crop / S)[:, None], (lk.reshape(B, S) > 0) & own

    def render(
        self,
        R_cam_obj: torch.Tensor,
        t_cam_obj_mm: torch.Tensor,
        K_crop: torch.Tensor,
        out_hw: tuple[int, int],
        *,
        seed: int | None = None,
        spp: int | None = None,
        spp_grad: int | None = None,
    ) -> CropRender:
        """Render B crops; differentiable w.r.t. ``R_cam_obj`` and ``t_cam_obj_mm`` (not K).

        Args:
            R_cam_obj: object -> camera rotations (e.g. ``training.pose.rot6d_to_matrix`` of rot6d).
            t_cam_obj_mm: object centre in the OpenCV camera frame, mm (t_z > 0).
            K_crop: each crop's intrinsics in its own pixels (``training.crops.crop_intrinsics``);
                last row (0, 0, 1), fx, fy > 0.
            out_hw: (H, W) of the crops.
            seed: MC seed of the coverage rays and edge samples (crop i uses a seed derived from
                (seed, i)); None: a new one per call. The same seed gives the same samples (finite
                differences need it).
            spp, spp_grad: override the renderer's sample counts for this call.

        Returns:
            CropRender(mask, normals_cam, hit, interior).

        Shape:
            R_cam_obj (B, 3, 3), t_cam_obj_mm (B, 3), K_crop (B, 3, 3) -> mask (B, H, W),
            normals_cam (B, H, W, 3), hit and interior (B, H, W).
        """
        H, W = (int(out_hw[0]), int(out_hw[1]))
        if H < 1 or W < 1:
            raise ValueError(f"out_hw: expected positive (H, W), got {out_hw}")
        B = R_cam_obj.shape[0] if R_cam_obj.ndim == 3 and R_cam_obj.shape[0] > 0 else -1
        if R_cam_obj.shape != (B, 3, 3) or t_cam_obj_mm.shape != (B, 3) or K_crop.shape != (B, 3, 3):
            raise ValueError(
                f"expected R_cam_obj (B, 3, 3), t_cam_obj_mm (B, 3), K_crop (B, 3, 3) with B >= 1; got "
                f"{tuple(R_cam_obj.shape)}, {tuple(t_cam_obj_mm.shape)}, {tuple(K_crop.shape)}"
            )
        dev = self.device
        Kc = K_crop.detach().to(device=dev, dtype=torch.float64)
        last_row = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64, device=dev)
        if not torch.allclose(Kc[:, 2], last_row.expand(B, 3)) or bool((Kc[:, 0, 0] <= 0).any()):
            raise ValueError("K_crop: expected last row (0, 0, 1) and fx, fy > 0")
        if bool((Kc[:, 1, 1] <= 0).any()) or bool((Kc[:, 1, 0] != 0).any()):
            raise ValueError("K_crop: expected fy > 0 and K[1, 0] = 0")
        self._activate()
        import drjit as dr

        if self._wrapped is None:
            self._wrapped = dr.wrap(source="torch", target="drjit")(self._trace_dr)
        if seed is None:
            seed = self._calls
        self._calls += 1
        seeds = [(int(seed) * 1_000_003 + i) % 2**63 for i in range(B)]
        gens = [torch.Generator().manual_seed(s) for s in seeds]
        spp_i, spp_g = int(spp or self.spp), int(spp_grad or spp or self.spp_grad)
        R = R_cam_obj.to(device=dev, dtype=torch.float32)
        t = t_cam_obj_mm.to(device=dev, dtype=torch.float32)
        K, K_inv = Kc.float(), torch.linalg.inv(Kc).float()
        with torch.no_grad():
            p_obj, n_out, seg_px, valid = self._edge_samples(
                R.detach(), t.detach(), K, (H, W), spp_g * (H + W), gens
            )
        S = p_obj.shape[1]

        def per(x, n):  # (B, ...) -> (B n, k): each crop's flattened pose, once per pixel / edge sample
            return x.reshape(B, 1, -1).expand(B, n, -1).reshape(B * n, -1)

        centre_hit, normals, coverage, x_edge, probe_hit = self._wrapped(
            per(R, H * W),
            per(t, H * W),
            R.detach(),
            t.detach(),
            K,
            K_inv,
            torch.tensor(seeds, dtype=torch.int64, device=dev),
            (H, W),
            spp_i,
            torch.arange(B, device=dev, dtype=torch.int32).repeat_interleave(S),
            per(R, S),
            per(t, S),
            p_obj.reshape(-1, 3).contiguous(),
            n_out.reshape(-1, 2).contiguous(),
        )
        weight = (1.0 - probe_hit.reshape(B, S)) * seg_px  # (B, S): 0 where the edge is not the silhouette
        x_edge = x_edge.reshape(B, S, 2)
        boundary = weight * ((x_edge - x_edge.detach()) * n_out).sum(-1)  # value 0, gradient not
        col, row = torch.round(x_edge.detach()).long().unbind(-1)  # the pixel each sample falls in
        inside = (col >= 0) & (col < W) & (row >= 0) & (row < H) & valid
        pixel = torch.where(inside, torch.arange(B, device=dev)[:, None] * (H * W) + row * W + col, -1)
        keep = (pixel >= 0) & (weight != 0)
        mask = coverage.detach().index_add(0, pixel[keep], boundary[keep]).reshape(B, H, W)
        hit = centre_hit.reshape(B, H, W).detach() > 0.5
        miss = (~hit).to(torch.float32)[:, None]
        interior = hit & (torch.nn.functional.max_pool2d(miss, 3, stride=1, padding=1)[:, 0] == 0)
        return CropRender(mask, normals.reshape(B, H, W, 3), hit, interior)

    def _activate(self):
        return activate_variant(self.variant)
