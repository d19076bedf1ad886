"""Differentiable renderer for self-supervision (S2P3): object pose -> silhouette and normal map per crop.

How it works (docs/diffrender.md has the measurements):

* Mitsuba 3 in ``llvm_ad_rgb`` (``cuda_ad_rgb`` for CUDA tensors): the projective integrators do not
  run in the polarised variants, so nothing polarised is rendered here. The polarisation the normals
  imply comes from ``polarimetry.inverse_model``, the function the rest of the project uses
  (``training.selfsup.physics_dop``).
* Geometry moves, the sensor does not: only moving vertices get boundary gradients (sensor and
  instance transforms do not). Each crop's mesh is put into the OpenCV camera frame by its pose
  (p_cam = R_cam_obj p_obj + t_cam_obj, mm) and then by M = K0^-1 K_crop, K0 a fixed canonical
  camera. M keeps z and maps the ray of pixel (u, v) under K_crop onto the ray of the same pixel under
  K0, so the canonical sensor sees exactly the silhouette K_crop would (fx != fy and skew included),
  and every crop is rendered by the same sensor: no sensor parameter changes between calls.
* Silhouette: ``direct_projective`` (continuous and indirect terms off: ``sppc = sppi = 0``) of a
  black object in front of a white constant environment; mask = 1 - image, i.e. the pixel's coverage
  (box filter, ``spp`` samples, MC estimate) with boundary gradients.
* Normals: one ray per pixel centre cast in Dr.Jit (``scene.ray_intersect``), the shading normal
  interpolated from the vertex normals R_cam_obj n_obj (set directly, so the shear M never touches
  them), negated on back faces as in ``datagen.render.ground_truth`` (docs/conventions.md, "Frames").
  These carry interior gradients only; the mask supplies the boundary signal.
* One scene per crop slot, built once and reused (vertex buffers replaced through ``mi.traverse``);
  the scene graph never changes, so kernels compile on the first call only.
* torch <-> Dr.Jit through ``drjit.wrap(source="torch", target="drjit")``.

Mitsuba has one active variant per process and switching costs about 0.3 s, so ``render`` activates
this renderer's variant only when another one is active and does not switch back; a backward pass
re-activates it too. The scenes hold the geometry of the last ``render`` call: backpropagating
through an earlier call raises (``RuntimeError``) instead of returning gradients of the wrong pose.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch

__all__ = ["DiffRenderer", "CropRender", "canonical_intrinsics", "VARIANT_CPU"]
__all__ += ["VARIANT_CUDA", "facing_normals", "activate_variant", "positions_key"]

VARIANT_CPU = "llvm_ad_rgb"
VARIANT_CUDA = "cuda_ad_rgb"
CV_TO_MITSUBA_CAM = np.diag([-1.0, -1.0, 1.0, 1.0])  # OpenCV camera axes -> Mitsuba's (x left, y up)
NEAR_CLIP = 1e-2  # in the mesh's units (mm)
FAR_CLIP = 1e7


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


def canonical_intrinsics(height: int, width: int) -> np.ndarray:
    """K0 of the renderer's fixed sensor: f = width, principal point at the image centre. (3, 3) float64."""
    return np.array([[width, 0.0, (width - 1) / 2], [0.0, width, (height - 1) / 2], [0.0, 0.0, 1.0]])


def facing_normals(si, d):
    """Shading normals of ray hits turned to face the ray (back faces negated), as the dataset's normal
    maps (``datagen.render.ground_truth``). si: ``mi.SurfaceInteraction3f``; d: the ray directions."""
    import drjit as dr

    return dr.select(dr.dot(si.n, d) > 0, -si.sh_frame.n, si.sh_frame.n)


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals of a triangle mesh (for meshes given without normals)."""
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 x area
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


class _BackwardGuard(torch.autograd.Function):
    """Identity on the outputs; on the way back, before Dr.Jit runs, calls ``check`` (variant, staleness)."""

    @staticmethod
    def forward(ctx, check, *tensors):
        ctx.check = check
        return tuple(t.view_as(t) for t in tensors)

    @staticmethod
    def backward(ctx, *grads):
        ctx.check()
        return (None, *grads)


class _CropScene:
    """One crop slot: a scene (black mesh, white constant environment, canonical sensor) and its params."""

    def __init__(self, mi, n_vertices: int, faces: np.ndarray, normals: np.ndarray, height: int, width: int):
        props = mi.Properties()
        props["bsdf"] = mi.load_dict({"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.0}})
        mesh = mi.Mesh("object", n_vertices, len(faces), props=props, has_vertex_normals=True)
        mp = mi.traverse(mesh)
        mp["faces"] = mi.UInt32(faces.ravel())
        mp[positions_key(mp, "")] = mi.Float(np.tile([0.0, 0.0, 1.0], n_vertices).astype(np.float32))
        mp["vertex_normals"] = mi.Float(normals.ravel())
        mp.update()
        fx = canonical_intrinsics(height, width)[0, 0]
        self.scene = mi.load_dict(
            {
                "type": "scene",
                "integrator": {"type": "direct_projective", "sppc": 0, "sppi": 0},
                "sensor": {
                    "type": "perspective",
                    "fov_axis": "x",
                    "fov": math.degrees(2.0 * math.atan(width / (2.0 * fx))),
                    "near_clip": NEAR_CLIP,
                    "far_clip": FAR_CLIP,
                    "to_world": mi.ScalarTransform4f(CV_TO_MITSUBA_CAM.tolist()),
                    "film": {
                        "type": "hdrfilm",
                        "width": width,
                        "height": height,
                        "rfilter": {"type": "box"},
                        "sample_border": True,
                        "pixel_format": "rgb",
                    },
                    "sampler": {"type": "independent", "sample_count": 4},
                },
                "object": mesh,
                "environment": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}},
            }
        )
        self.params = mi.traverse(self.scene)
        self.key_positions = positions_key(self.params, "object.")
        self.key_normals = "object.vertex_normals"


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


class DiffRenderer:
    """Silhouettes and camera-frame normal maps of one object at B poses, differentiable in the pose.

    Built once per object; ``render`` takes a batch of poses and crop intrinsics (module docstring).

    Args:
        vertices_mm: (V, 3) model vertices, object frame, mm.
        faces: (F, 3) triangle vertex indices.
        vertex_normals: (V, 3) model vertex normals (the PLY's, as the dataset's normal maps use);
            None: area-weighted normals of the faces.
        spp: samples per pixel of the mask (its noise); ``spp_grad`` those of its gradient (default spp).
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
        n = _vertex_normals(v, f) if vertex_normals is None else np.asarray(vertex_normals, np.float64)
        if n.shape != v.shape or not np.all(np.isfinite(n)):
            raise ValueError(f"vertex_normals: expected finite {v.shape}, got shape {n.shape}")
        if int(spp) < 1 or (spp_grad is not None and int(spp_grad) < 1):
            raise ValueError(f"spp, spp_grad: must be >= 1, got {spp}, {spp_grad}")
        self.device = torch.device(device)
        self.variant = VARIANT_CUDA if self.device.type == "cuda" else VARIANT_CPU
        self.spp, self.spp_grad = int(spp), int(spp_grad or spp)
        self._faces = f.astype(np.uint32)
        self._v_obj = torch.tensor(v, dtype=torch.float32, device=self.device)
        self._n_obj = torch.tensor(n, dtype=torch.float32, device=self.device)
        self._scenes: dict[tuple[int, int], list[_CropScene]] = {}
        self._rays: dict[tuple[int, int], object] = {}
        self._generation = 0  # render() calls so far: a backward checks its scenes were not reused
        self._calls = 0
        self._mi = self._activate()
        self._wrapped = None

    # -- Mitsuba side -------------------------------------------------------------------------
    def _activate(self):
        return activate_variant(self.variant)

    def _slots(self, batch: int, hw: tuple[int, int]) -> list[_CropScene]:
        pool = self._scenes.setdefault(hw, [])
        if len(pool) < batch:  # new slots only: render() calls this every time
            normals = self._n_obj.cpu().numpy().astype(np.float32)
            while len(pool) < batch:
                pool.append(_CropScene(self._mi, len(self._v_obj), self._faces, normals, *hw))
        return pool[:batch]

    def _pixel_rays(self, hw: tuple[int, int]):
        """Canonical rays through the pixel centres (row-major), cached per image size."""
        if hw not in self._rays:
            mi = self._mi
            H, W = hw
            K0 = canonical_intrinsics(H, W)
            v, u = np.divmod(np.arange(H * W), W)
            d = np.stack([(u - K0[0, 2]) / K0[0, 0], (v - K0[1, 2]) / K0[1, 1], np.ones(H * W)])
            d = (d / np.linalg.norm(d, axis=0)).astype(np.float32)
            self._rays[hw] = mi.Ray3f(mi.Point3f(0.0, 0.0, 0.0), mi.Vector3f(*d))
        return self._rays[hw]

    def _render_dr(self, verts, normals, hw, seeds, spp, spp_grad):
        """Dr.Jit side (wrapped): per crop, vertex buffers -> coverage (H, W), normals (H, W, 3), hit."""
        import drjit as dr

        mi = self._mi
        H, W = hw
        rays = self._pixel_rays(hw)
        masks, nmaps, hits = [], [], []
        for slot, v_i, n_i, seed in zip(self._slots(len(verts), hw), verts, normals, seeds, strict=True):
            slot.params[slot.key_positions] = v_i.array
            slot.params[slot.key_normals] = n_i.array
            slot.params.update()
            img = mi.render(
                slot.scene, slot.params, spp=spp, spp_grad=spp_grad, seed=seed, seed_grad=seed ^ 0x5BD1E995
            )
            masks.append(1.0 - img[:, :, 0])
            si = slot.scene.ray_intersect(rays, ray_flags=mi.RayFlags.All, coherent=True)
            hit = si.is_valid()
            n = facing_normals(si, rays.d)
            n = dr.select(hit, n, 0.0)
            nmaps.append(mi.TensorXf(dr.ravel(n), shape=(H, W, 3)))
            hits.append(mi.TensorXf(dr.select(hit, 1.0, 0.0), shape=(H, W)))
        return masks, nmaps, hits

    # -- torch side ---------------------------------------------------------------------------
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
            seed: MC seed of the mask (crop i uses a seed derived from (seed, i)); None: a new one per
                call. The same seed gives the same samples (finite differences need it).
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
        Kc = K_crop.detach().to(device=self.device, dtype=torch.float64)
        last_row = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64, device=self.device)
        if not torch.allclose(Kc[:, 2], last_row.expand(B, 3)) or bool((Kc[:, 0, 0] <= 0).any()):
            raise ValueError("K_crop: expected last row (0, 0, 1) and fx, fy > 0")
        if bool((Kc[:, 1, 1] <= 0).any()) or bool((Kc[:, 1, 0] != 0).any()):
            raise ValueError("K_crop: expected fy > 0 and K[1, 0] = 0")
        self._activate()
        import drjit as dr

        if self._wrapped is None:
            self._wrapped = dr.wrap(source="torch", target="drjit")(self._render_dr)
        K0_inv = torch.linalg.inv(torch.as_tensor(canonical_intrinsics(H, W), device=self.device))
        M = (K0_inv @ Kc).to(torch.float32)  # (B, 3, 3): K_crop rays -> canonical rays, z kept
        R = R_cam_obj.to(device=self.device, dtype=torch.float32)
        t = t_cam_obj_mm.to(device=self.device, dtype=torch.float32)
        p_cam = self._v_obj @ R.transpose(-1, -2) + t[:, None, :]  # (B, V, 3)
        p_canon = p_cam @ M.transpose(-1, -2)
        n_cam = self._n_obj @ R.transpose(-1, -2)
        if seed is None:
            seed = self._calls
        self._calls += 1
        seeds = [(int(seed) * 1_000_003 + i) % 2**32 for i in range(B)]
        spp_i, spp_g = int(spp or self.spp), int(spp_grad or spp or self.spp_grad)
        masks, nmaps, hits = self._wrapped(
            [p for p in p_canon.contiguous()], [n for n in n_cam.contiguous()], (H, W), seeds, spp_i, spp_g
        )
        self._generation += 1
        generation = self._generation

        def check():
            if self._generation != generation:
                raise RuntimeError(
                    "DiffRenderer: backward through a render() call whose scenes were re-rendered since; "
                    "call backward before the next render() (or use a second DiffRenderer)"
                )
            self._activate()

        mask, normals = torch.stack(masks), torch.stack(nmaps)
        if mask.requires_grad or normals.requires_grad:
            mask, normals = _BackwardGuard.apply(check, mask, normals)
        hit = torch.stack(hits).detach() > 0.5
        miss = (~hit).to(torch.float32)[:, None]
        interior = hit & (torch.nn.functional.max_pool2d(miss, 3, stride=1, padding=1)[:, 0] == 0)
        return CropRender(mask, normals, hit, interior)
