"""training.diffrender: silhouettes and normals against closed forms, pose gradients against central
finite differences, kernel reuse across iterations, and the torch bridge.

Tiny procedural meshes (icospheres, an ellipsoid), 32 x 32 crops. Mitsuba's pip variants are float32,
so the finite differences use high spp, the same seed on both sides and steps of 0.5 deg / 0.5 % of
the distance (docs/diffrender.md lists the measured errors).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

pytest.importorskip("mitsuba")
trimesh = pytest.importorskip("trimesh")

import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402

from polarimetry import inverse_model  # noqa: E402
from training.diffrender import DiffRenderer, cast_rays, static_scene  # noqa: E402
from training.selfsup import physics_dop  # noqa: E402


def physics_loss(rho, normals, K, eta, valid):
    """The batch mean of the per-sample L_physics."""
    return physics_dop(rho, normals, K, eta, valid).mean()


pytestmark = pytest.mark.usefixtures("one_torch_thread", "two_drjit_threads")

HW = (32, 32)
T0_MM = (-10.0, 6.0, 400.0)
# off-centre principal point and fx != fy: the canonical-sensor shear must reproduce both
K_CROP = np.array([[110.0, 0.0, 17.2], [0.0, 95.0, 14.1], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def two_drjit_threads():
    n = dr.thread_count()
    dr.set_thread_count(2)
    yield
    dr.set_thread_count(n)


def _sphere(radius_mm: float, subdiv: int = 3):
    m = trimesh.creation.icosphere(subdiv, radius=radius_mm)
    return np.asarray(m.vertices), np.asarray(m.faces), np.asarray(m.vertex_normals)


def _ellipsoid():
    v, f, _ = _sphere(1.0, 3)
    return v * [48.0, 34.0, 22.0], f  # normals: the renderer's area-weighted ones


def _batch(*arrays):
    return [torch.as_tensor(np.asarray(a), dtype=torch.float32)[None] for a in arrays]


def _pixel_rays(K, hw, sub: int = 1):
    """Unit rays through a sub x sub grid inside each pixel (centre only for sub = 1). (H, W, sub^2, 3)."""
    H, W = hw
    o = (np.arange(sub) + 0.5) / sub - 0.5
    ou, ov = [a.ravel() for a in np.meshgrid(o, o)]
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    uv1 = np.stack([u[..., None] + ou, v[..., None] + ov, np.ones((H, W, sub * sub))], -1)
    d = uv1 @ np.linalg.inv(K).T
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _sphere_hit(d, c, r):
    """Closed-form ray (from the origin) / sphere: hit mask, hit point."""
    b = d @ c
    disc = b * b - (c @ c - r * r)
    t = b - np.sqrt(np.maximum(disc, 0.0))
    return (disc >= 0) & (t > 0), t[..., None] * d


def _rotvec_pose(params: torch.Tensor, R0: torch.Tensor, t0: torch.Tensor):
    """(omega (3), dt (3)) -> R = exp([omega]x) R0, t = t0 + dt; differentiable."""
    w = params[:3]
    z = torch.zeros((), dtype=w.dtype)
    Wx = torch.stack(
        [torch.stack([z, -w[2], w[1]]), torch.stack([w[2], z, -w[0]]), torch.stack([-w[1], w[0], z])]
    )
    return (torch.linalg.matrix_exp(Wx) @ R0.to(w.dtype))[None], (t0.to(w.dtype) + params[3:])[None]


def _R(deg_xyz) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", deg_xyz, degrees=True).as_matrix()


# -- (a) forward against closed forms ------------------------------------------------------------


def test_sphere_silhouette_is_the_projected_disc():
    """Coverage of a sphere (icosphere, 1280 faces) vs its exact per-pixel coverage (32 x 32 ray grid:
    an 8 x 8 grid misses slivers of the disc that jittered samples find)."""
    r_mm, c = 40.0, np.array(T0_MM)
    v, f, n = _sphere(r_mm)
    out = DiffRenderer(v, f, n, spp=64).render(*_batch(np.eye(3), c, K_CROP), HW, seed=3)
    mask = out.mask[0].detach().numpy()
    hit, _ = _sphere_hit(_pixel_rays(K_CROP, HW, 32), c, r_mm)
    coverage = hit.mean(-1)
    assert 0.05 < coverage.mean() < 0.6  # the disc lies inside the crop, off its centre
    assert abs(mask.sum() / coverage.sum() - 1) < 0.01  # polygon of 1280 faces: ~0.3 % smaller
    assert np.abs(mask - coverage).mean() < 0.01
    assert np.all(mask[coverage == 0] == 0)  # the inscribed polygon covers nothing outside the disc
    assert mask[coverage == 1].min() > 0.9


def test_sphere_normals_are_radial_at_interior_pixels():
    r_mm, c = 40.0, np.array(T0_MM)
    v, f, n = _sphere(r_mm, 4)
    out = DiffRenderer(v, f, n).render(*_batch(np.eye(3), c, K_CROP), HW, seed=0)
    hit, p = _sphere_hit(_pixel_rays(K_CROP, HW)[:, :, 0], c, r_mm)
    n_true = (p - c) / r_mm
    got = out.normals_cam[0].detach().numpy().astype(np.float64)
    assert (out.hit[0].numpy() != hit).sum() <= 4  # rim pixels of the faceted sphere at most
    inner = out.interior[0].numpy()
    assert inner.sum() > 100 and np.all(hit[inner])
    ang = np.degrees(np.arccos(np.clip((got[inner] * n_true[inner]).sum(-1), -1, 1)))
    assert ang.max() < 1.0 and ang.mean() < 0.3
    assert np.allclose(np.linalg.norm(got[inner], axis=-1), 1, atol=1e-5)
    assert np.all(got[~out.hit[0].numpy()] == 0)


def test_cast_rays_hits_and_normals_match_the_sphere_in_closed_form():
    """The non-differentiable cast (template banks): hits, radial normals facing the ray, and rays
    from inside the sphere hit its back faces with the normal negated (inward, towards the ray)."""
    r_mm = 30.0
    v, f, n = _sphere(r_mm, 4)
    _, scene, _ = static_scene(v, f, n)
    rng = np.random.default_rng(0)
    o = np.tile([0.0, 0.0, -100.0], (400, 1))
    d = np.c_[rng.uniform(-0.4, 0.4, (400, 2)), np.ones(400)]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    hit, n_obj = cast_rays(scene, o, d)
    hit_true, p = _sphere_hit(d, -o[0], r_mm)
    near_rim = np.abs(np.linalg.norm(np.cross(d, -o[0]), axis=1) - r_mm) < 0.5  # the faceting
    assert 50 < hit_true.sum() < 350 and np.all((hit == hit_true) | near_rim)
    ok = hit & hit_true & ~near_rim
    assert np.degrees(np.arccos(np.clip((n_obj[ok] * (p[ok] + o[ok]) / r_mm).sum(1), -1, 1))).max() < 1.0
    assert np.all(n_obj[~hit] == 0)
    d_in = rng.normal(size=(100, 3))
    d_in /= np.linalg.norm(d_in, axis=1, keepdims=True)
    hit_in, n_in = cast_rays(scene, np.zeros((100, 3)), d_in)  # from the centre: every ray hits
    assert hit_in.all() and (n_in * d_in).sum(1).max() < -0.99  # -d: facing back along the ray


# -- (b) gradients against central finite differences --------------------------------------------

STEPS = np.array([math.radians(0.5)] * 3 + [0.005 * np.linalg.norm(T0_MM)] * 3)
R_BASE = _R([20.0, -35.0, 50.0])


def _check_grad(ad_step: np.ndarray, fd_step: np.ndarray, what: str):
    """Per parameter, both as the loss change of one step: within 10 %, or where FD ~ 0
    (|FD| < 0.1 max |FD|) within 0.05 max |FD|."""
    big = np.abs(fd_step).max()
    rel = np.abs(ad_step - fd_step) / np.abs(fd_step)
    ok = (rel <= 0.10) | ((np.abs(fd_step) < 0.1 * big) & (np.abs(ad_step - fd_step) <= 0.05 * big))
    assert ok.all(), f"{what}: AD {ad_step}, FD {fd_step}, rel err {rel}"


def _ad_fd(loss_of, n_params: int = 6):
    x = torch.zeros(n_params, dtype=torch.float64, requires_grad=True)
    loss_of(x).backward()
    ad = x.grad.numpy() * STEPS
    fd = np.zeros(n_params)
    with torch.no_grad():
        for k in range(n_params):
            e = torch.zeros(n_params, dtype=torch.float64)
            e[k] = STEPS[k]
            fd[k] = 0.5 * (float(loss_of(e)) - float(loss_of(-e)))
    return ad, fd


def _torus():
    m = trimesh.creation.torus(30.0, 12.0, major_sections=48, minor_sections=24)
    return np.asarray(m.vertices), np.asarray(m.faces)


def _open_rectangle():
    """A 60 x 40 mm rectangle of two halves whose seam vertices are duplicated: an open mesh."""
    v = [
        [-30, -20, 0],
        [30, -20, 0],
        [30, 20, 0],
        [-30, 20, 0],
        [0, -20, 0],
        [0, 20, 0],
        [0, -20, 0],
        [0, 20, 0],
    ]
    return np.array(v, dtype=float), np.array([[0, 4, 5], [0, 5, 3], [6, 1, 2], [6, 2, 7]])


SHAPES = {"ellipsoid": _ellipsoid, "torus": _torus, "rectangle": _open_rectangle}


@pytest.mark.slow
@pytest.mark.parametrize(
    "shape, R_deg",
    [
        ("ellipsoid", (20.0, -35.0, 50.0)),
        # non-convex, tilted 60 deg: contour edges hidden behind the near side and a hole whose rim
        # lies in front of the far side, which the edge probes must tell from the outer silhouette
        ("torus", (60.0, 20.0, 10.0)),
        # open edges (always silhouette candidates) seen from either side; the split seam is welded
        ("rectangle", (30.0, -20.0, 15.0)),
        ("rectangle", (150.0, 10.0, 0.0)),
    ],
)
def test_mask_loss_gradient_matches_finite_differences(shape, R_deg):
    v, f = SHAPES[shape]()
    r = DiffRenderer(v, f, spp=512, spp_grad=2048)
    R0, t0 = torch.as_tensor(_R(R_deg)), torch.tensor(T0_MM, dtype=torch.float64)
    K = torch.as_tensor(K_CROP)[None]
    # L1 against a binary mask (a pseudo label) of another pose: linear in the coverage, so the
    # finite differences see no sub-pixel kinks (a squared loss of the coverage has them)
    R_t, t_t = R0 @ torch.as_tensor(_R([10.0, -8.0, 12.0])), t0 + torch.tensor([6.0, -5.0, 25.0])
    target = (r.render(R_t[None], t_t[None], K, HW, seed=1).mask.detach() > 0.5).float()

    def loss_of(x):
        R, t = _rotvec_pose(x, R0, t0)
        return (r.render(R, t, K, HW, seed=7).mask - target).abs().mean()

    ad, fd = _ad_fd(loss_of)
    _check_grad(ad, fd, "mask loss")


def test_physics_loss_gradient_matches_finite_differences():
    v, f = _ellipsoid()
    r = DiffRenderer(v, f, spp=1)
    R0, t0 = torch.as_tensor(R_BASE), torch.tensor(T0_MM, dtype=torch.float64)
    K = torch.as_tensor(K_CROP)[None]
    base = r.render(R0[None], t0[None], K, HW, seed=0)
    valid = base.interior  # fixed: the interior pixels of the unperturbed pose
    assert valid.sum() > 150
    # unpolarised on the left (min picks rho_d <= rho_s), fully polarised on the right (1 - rho_s):
    # both branches, and no pixel's |.| or min kink is crossed within a step
    rho = torch.where(torch.arange(HW[1]) < HW[1] // 2, 0.0, 1.0).double().expand(1, *HW)

    def loss_of(x):
        R, t = _rotvec_pose(x, R0, t0)
        n = r.render(R, t, K, HW, seed=0).normals_cam.double()
        return physics_loss(rho, n, K, 1.5, valid)

    ad, fd = _ad_fd(loss_of)
    _check_grad(ad, fd, "physics loss")


# -- (c) kernels compile once --------------------------------------------------------------------


def test_iterations_2_to_10_compile_no_kernel():
    """A training-like loop (new pose, new seed, backward) launches only kernels of iteration 1."""
    v, f = _ellipsoid()
    r = DiffRenderer(v, f, spp=2)
    K = torch.as_tensor(np.stack([K_CROP, K_CROP * [[0.9], [1.1], [1]]]))
    rho = torch.full((2, *HW), 0.1)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()  # drop what came before
        seen, new, not_cached = set(), [], []
        for it in range(10):
            x = torch.tensor([0.02 * it, -0.01 * it, 0.03, 0.5 * it, -0.3 * it, 2.0 * it], requires_grad=True)
            R, t = zip(*[_rotvec_pose(x, torch.as_tensor(R_BASE), torch.tensor(T0_MM)) for _ in range(2)])
            out = r.render(torch.cat(R), torch.cat(t), K, HW)
            loss = out.mask.mean() + physics_loss(rho, out.normals_cam, K, 1.5, out.interior)
            loss.backward()
            kernels = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
            if it == 0:
                seen = {k["hash"] for k in kernels}
            else:
                new += [(it, k["hash"]) for k in kernels if k["hash"] not in seen]
                not_cached += [(it, k["hash"]) for k in kernels if not k["cache_hit"]]
            assert kernels
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
        dr.kernel_history()
    assert not new and not not_cached, f"new kernels {new}, compiled {not_cached}"


def test_gradients_are_the_same_on_every_run_with_several_threads():
    """With 4 Dr.Jit threads the pose gradient of the mask and physics losses is bit-identical run to
    run: no reduction over a crop's pixels happens in Dr.Jit, whose atomic scatter-add would sum in
    thread order (a 40-step fine-tuning on two threads ended 7e-3 apart in the weights)."""
    v, f = _ellipsoid()
    r = DiffRenderer(v, f, spp=2)
    K = torch.as_tensor(np.stack([K_CROP, K_CROP * [[0.9], [1.1], [1]]] * 2))
    rho = torch.full((4, *HW), 0.1)
    threads = dr.thread_count()
    dr.set_thread_count(4)
    try:
        grads = []
        for _ in range(4):
            x = torch.tensor([0.02, -0.01, 0.03, 0.5, -0.3, 2.0], dtype=torch.float64, requires_grad=True)
            R, t = zip(*[_rotvec_pose(x * (1 + 0.1 * i), torch.as_tensor(R_BASE), torch.tensor(T0_MM))
                         for i in range(4)])  # fmt: skip
            out = r.render(torch.cat(R), torch.cat(t), K, HW, seed=3)
            (out.mask.mean() + physics_loss(rho, out.normals_cam, K, 1.5, out.interior)).backward()
            grads.append(x.grad.clone())
    finally:
        dr.set_thread_count(threads)
    assert torch.count_nonzero(grads[0]) == 6
    for g in grads[1:]:
        assert torch.equal(g, grads[0]), (g - grads[0]).abs().max()


# -- (d) the torch bridge ------------------------------------------------------------------------


def test_one_gradient_step_reduces_the_mask_loss():
    v, f = _ellipsoid()
    r = DiffRenderer(v, f, spp=64)
    R0, K = torch.as_tensor(R_BASE), torch.as_tensor(K_CROP)[None]
    t_true = torch.tensor(T0_MM)
    target = (r.render(R0[None], t_true[None], K, HW, seed=1).mask.detach() > 0.5).float()
    x = torch.tensor([0.06, -0.04, 0.05, 3.0, -2.0, 15.0], requires_grad=True)  # ~4 deg, 3 mm, 15 mm off

    def loss_at(p, seed):
        R, t = _rotvec_pose(p, R0, t_true)
        return (r.render(R, t, K, HW, seed=seed).mask - target).abs().mean()

    loss = loss_at(x, 5)
    loss.backward()
    assert x.grad is not None and torch.all(torch.isfinite(x.grad)) and x.grad.abs().sum() > 0
    g = x.grad * torch.tensor(STEPS, dtype=x.dtype)  # precondition: rotation and translation steps
    with torch.no_grad():
        # 2 preconditioned steps (~4 mm): the L1 gradient does not shrink near the optimum, so a much
        # longer step overshoots the 3 mm offset in t_x
        x_new = x - 2.0 * g / g.norm() * torch.tensor(STEPS, dtype=x.dtype)
        assert float(loss_at(x_new, 5)) < 0.9 * float(loss_at(x.detach(), 5))


def test_backward_survives_another_variant_and_an_interleaved_render():
    """A backward needs no Mitsuba state: it works after a variant switch, and through an earlier
    render() call it returns that call's gradient (the same as backpropagating it at once)."""
    v, f, n = _sphere(30.0, 2)
    mi.set_variant("llvm_ad_spectral_polarized")  # what datagen leaves behind
    r = DiffRenderer(v, f, n, spp=4)
    assert mi.variant() == r.variant
    K = torch.as_tensor(K_CROP)[None]

    def grad_of(out, t):
        (out.mask.sum() + out.normals_cam[..., 2].sum()).backward()
        g, t.grad = t.grad.clone(), None
        return g

    t = torch.tensor([T0_MM], requires_grad=True)
    g_now = grad_of(r.render(torch.eye(3)[None], t, K, HW, seed=2), t)
    assert torch.all(torch.isfinite(g_now)) and g_now.abs().sum() > 0
    first = r.render(torch.eye(3)[None], t, K, HW, seed=2)
    mi.set_variant("llvm_ad_spectral_polarized")  # switched between forward and backward
    r.render(torch.eye(3)[None], t.detach() + 5.0, K, HW, seed=3)  # another pose in between
    assert torch.allclose(grad_of(first, t), g_now, rtol=1e-5, atol=1e-6)


def test_physics_loss_is_zero_for_the_model_it_inverts():
    r_mm, c = 40.0, np.array(T0_MM)
    v, f, n = _sphere(r_mm, 3)
    K = torch.as_tensor(K_CROP)[None]
    out = DiffRenderer(v, f, n).render(*_batch(np.eye(3), c, K_CROP), HW, seed=0)
    pred = inverse_model(out.normals_cam, 1.5, K=K)
    spec = out.interior & (torch.arange(HW[1]) < 16)  # left half specular, right half diffuse
    rho = torch.where(spec, pred.rho_s, pred.rho_d)
    assert float(physics_loss(rho, out.normals_cam, K, 1.5, out.interior)) < 1e-7
    assert float(physics_loss(rho + 0.05, out.normals_cam, K, 1.5, out.interior)) > 0.01
    assert float(physics_loss(rho, out.normals_cam, K, 1.5, torch.zeros_like(out.interior))) == 0


def test_an_object_out_of_view_renders_nothing_and_has_zero_gradient():
    v, f, n = _sphere(30.0, 1)
    t = torch.tensor([[0.0, 0.0, -400.0], [900.0, 0.0, 400.0]], requires_grad=True)  # behind, beside
    out = DiffRenderer(v, f, n).render(
        torch.eye(3).expand(2, 3, 3), t, torch.as_tensor(K_CROP).expand(2, 3, 3), HW
    )
    (out.mask.sum() + out.normals_cam.sum()).backward()
    assert float(out.mask.detach().abs().sum()) == 0 and not out.hit.any()
    assert torch.equal(t.grad, torch.zeros_like(t))


def test_rejects_bad_inputs():
    v, f, n = _sphere(30.0, 1)
    with pytest.raises(ValueError, match="faces"):
        DiffRenderer(v, f + len(v))
    r = DiffRenderer(v, f, n)
    K = torch.as_tensor(K_CROP)[None]
    with pytest.raises(ValueError, match="R_cam_obj"):
        r.render(torch.eye(3), torch.tensor([T0_MM]), K, HW)
    with pytest.raises(ValueError, match="K_crop"):
        r.render(torch.eye(3)[None], torch.tensor([T0_MM]), K * 2, HW)
