"""Normal priors and the inverted physical model on analytic spheres, with and without intrinsics."""

import math

import numpy as np
import pytest
import torch

import polarimetry as pol


def wide_K(width, height, fov_deg=100.0):
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])


def reference_frames(K, H, W):
    """Independent per-pixel frames, written from the definition in docs/conventions.md
    ("Polarisation") with explicit components."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = (v - cy) / fy
    x = (u - cx - s * y) / fx
    d = np.stack([x, y, np.ones_like(x)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    xr = np.stack([d[..., 2], np.zeros_like(x), -d[..., 0]], -1)
    xr /= np.linalg.norm(xr, axis=-1, keepdims=True)
    yr = np.cross(d, xr)
    return d, xr, yr


def sphere_normals(K, H, W, centre, radius):
    """Outward normals of a sphere at the first ray hit; mask of hits."""
    d, xr, yr = reference_frames(K, H, W)
    c = np.asarray(centre, dtype=np.float64)
    b = (d * c).sum(-1)
    disc = b**2 - (c @ c - radius**2)
    hit = disc > 0
    t = b - np.sqrt(np.where(hit, disc, 0))
    n = (t[..., None] * d - c) / radius
    return n, hit, d, xr, yr


def angle_deg(a, b):
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1, 1)))


def pi_partner(n, d, xr, yr):
    """The normal with azimuth + pi (same zenith): the azimuth ambiguity of polarisation."""
    cos_t = -(n * d).sum(-1, keepdims=True)
    return -(n * xr).sum(-1, keepdims=True) * xr - (n * yr).sum(-1, keepdims=True) * yr - cos_t * d


def synth_stokes(rho, aolp):
    return np.stack([np.ones_like(rho), rho * np.cos(2 * aolp), rho * np.sin(2 * aolp)])


@pytest.fixture(params=["orthographic", "wide_K_off_axis"])
def sphere(request):
    H, W = 48, 64
    if request.param == "orthographic":
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        x, y = (u - 40) / 20.0, (v - 20) / 20.0
        hit = x**2 + y**2 < 0.995**2
        nz = -np.sqrt(np.clip(1 - x**2 - y**2, 0, 1))
        n = np.stack([x, y, nz], -1)
        d = np.broadcast_to([0.0, 0.0, 1.0], n.shape)
        xr = np.broadcast_to([1.0, 0.0, 0.0], n.shape)
        yr = np.broadcast_to([0.0, 1.0, 0.0], n.shape)
        return None, n, hit, d, xr, yr
    K = wide_K(W, H, 100.0)
    # centre ~ 25 deg off axis: per-pixel frames matter here
    n, hit, d, xr, yr = sphere_normals(K, H, W, centre=[0.55, 0.3, 1.2], radius=0.45)
    return K, n, hit, d, xr, yr


@pytest.mark.parametrize("eta", [1.5, 2.75])
def test_diffuse_prior_recovers_normal(sphere, eta):
    K, n, hit, d, xr, yr = sphere
    theta = np.arccos(np.clip(-(n * d).sum(-1), -1, 1))
    alpha = np.arctan2((n * yr).sum(-1), (n * xr).sum(-1))
    S = synth_stokes(pol.rho_diffuse(theta, eta), alpha)
    n_d, _, _, valid = pol.normal_priors(S, eta, K=K, return_valid=True)
    assert n_d.shape == n.shape
    err = np.minimum(angle_deg(n_d, n), angle_deg(n_d, pi_partner(n, d, xr, yr)))
    sel = hit & (theta > math.radians(1.0))  # the azimuth is undefined at theta = 0
    assert sel.sum() > 150
    assert np.max(err[sel]) < 0.5
    assert valid[sel].all()


@pytest.mark.parametrize("eta", [1.5, 2.75])
def test_specular_priors_recover_normal_on_their_branch(sphere, eta):
    K, n, hit, d, xr, yr = sphere
    theta = np.arccos(np.clip(-(n * d).sum(-1), -1, 1))
    alpha = np.arctan2((n * yr).sum(-1), (n * xr).sum(-1))
    S = synth_stokes(pol.rho_specular(theta, eta), alpha + math.pi / 2)
    _, n_s1, n_s2 = pol.normal_priors(S, eta, K=K)
    tb = math.atan(eta)
    partner = pi_partner(n, d, xr, yr)
    for n_s, sel in [(n_s1, hit & (theta < tb - 0.01) & (theta > 0.02)), (n_s2, hit & (theta > tb + 0.01))]:
        err = np.minimum(angle_deg(n_s, n), angle_deg(n_s, partner))
        if sel.sum():
            assert np.max(err[sel]) < 0.5


def test_image_plane_azimuth_would_be_wrong_off_axis():
    """Guard for the per-pixel frame: dropping K on an off-axis sphere must cost degrees."""
    H, W = 48, 64
    K = wide_K(W, H, 100.0)
    n, hit, d, xr, yr = sphere_normals(K, H, W, centre=[0.55, 0.3, 1.2], radius=0.45)
    theta = np.arccos(np.clip(-(n * d).sum(-1), -1, 1))
    alpha = np.arctan2((n * yr).sum(-1), (n * xr).sum(-1))
    S = synth_stokes(pol.rho_diffuse(theta, 1.5), alpha)
    n_ortho = pol.normal_priors(S, 1.5)[0]
    err = np.minimum(angle_deg(n_ortho, n), angle_deg(n_ortho, pi_partner(n, d, xr, yr)))
    assert np.median(err[hit]) > 3.0


def test_ray_frames_match_reference_and_are_orthonormal():
    K = wide_K(40, 30, 110.0)
    K[0, 2] += 3.3  # off-centre principal point
    fr = pol.ray_frames(K, 30, 40)
    d, xr, yr = reference_frames(K, 30, 40)
    np.testing.assert_allclose(fr.d, d, atol=1e-12)
    np.testing.assert_allclose(fr.x, xr, atol=1e-12)
    np.testing.assert_allclose(fr.y, yr, atol=1e-12)
    for a, b in [(fr.d, fr.x), (fr.d, fr.y), (fr.x, fr.y)]:
        np.testing.assert_allclose((a * b).sum(-1), 0, atol=1e-12)
    # on the optical axis the frame is image right / image down
    K0 = np.array([[50.0, 0, 10], [0, 50, 10], [0, 0, 1]])
    f0 = pol.ray_frames(K0, 21, 21)
    np.testing.assert_allclose(f0.x[10, 10], [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(f0.y[10, 10], [0, 1, 0], atol=1e-15)
    # batched K
    fb = pol.ray_frames(np.stack([K0, K]), 30, 40)
    assert fb.d.shape == (2, 30, 40, 3)


def test_inverse_model_matches_forward_formulas(sphere):
    K, n, hit, d, xr, yr = sphere
    n_img = np.where(hit[..., None], n, 0.0)
    res, valid = pol.inverse_model(n_img, 1.5, K=K, return_valid=True)
    assert set(res._fields) == {"rho_d", "rho_s", "aolp_d", "aolp_s"} and res._fields[0] == "rho_d"
    theta = np.arccos(np.clip(-(n * d).sum(-1), -1, 1))
    alpha = np.arctan2((n * yr).sum(-1), (n * xr).sum(-1))
    np.testing.assert_allclose(res.rho_d[hit], pol.rho_diffuse(theta, 1.5)[hit], atol=1e-9)
    np.testing.assert_allclose(res.rho_s[hit], pol.rho_specular(theta, 1.5)[hit], atol=1e-9)
    diff = np.abs(np.mod(res.aolp_d - alpha, np.pi))
    assert np.max(np.minimum(diff, np.pi - diff)[hit & (theta > 0.01)]) < 1e-9
    diff = np.abs(np.mod(res.aolp_s - alpha - np.pi / 2, np.pi))
    assert np.max(np.minimum(diff, np.pi - diff)[hit & (theta > 0.01)]) < 1e-9
    assert valid.tolist() == hit.tolist()
    for f in res:
        assert np.all(np.isfinite(f))


def test_priors_invert_the_inverse_model():
    """Synthesise Stokes with inverse_model, recover with normal_priors: a closed loop."""
    H, W = 32, 32
    K = wide_K(W, H, 90.0)
    n, hit, d, xr, yr = sphere_normals(K, H, W, centre=[-0.2, 0.1, 1.0], radius=0.3)
    res = pol.inverse_model(np.where(hit[..., None], n, 0), 1.5, K=K)
    S = synth_stokes(res.rho_d, res.aolp_d)
    n_d = pol.normal_priors(S, 1.5, K=K)[0]
    theta = np.arccos(np.clip(-(n * d).sum(-1), -1, 1))
    err = np.minimum(angle_deg(n_d, n), angle_deg(n_d, pi_partner(n, d, xr, yr)))
    assert np.max(err[hit & (theta > 0.02)]) < 0.01


def test_inverse_model_gradcheck_including_fronto_parallel():
    K = torch.tensor(wide_K(3, 2, 60.0))
    fr = pol.ray_frames(K, 2, 3)
    n = -fr.d.clone()  # fronto-parallel everywhere ...
    n[0, 1] = n[0, 1] + torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)  # ... but one pixel
    n[1, 2] = n[1, 2] + torch.tensor([-0.1, 0.4, 0.2], dtype=torch.float64)
    n.requires_grad_(True)
    eta = torch.tensor(1.7, dtype=torch.float64, requires_grad=True)
    out = pol.inverse_model(n, eta, K=K)
    (out.rho_d.sum() + out.rho_s.sum() + out.aolp_d.sum()).backward()
    assert torch.all(torch.isfinite(n.grad)) and torch.isfinite(eta.grad)
    # gradcheck on the tilted pixels (the AoLP is undefined at exactly fronto-parallel ones)
    sub = n.detach()[[0, 1], [1, 2]][:, None, :].clone().requires_grad_(True)  # (2, 1, 3)
    assert torch.autograd.gradcheck(lambda x, e: tuple(pol.inverse_model(x, e)), (sub, eta))


def test_normal_priors_gradcheck_and_batched_inputs():
    rng = np.random.default_rng(3)
    rho = rng.uniform(0.05, 0.3, (2, 3, 4))
    phi = rng.uniform(0.1, 3.0, (2, 3, 4))
    S = torch.tensor(synth_stokes(rho, phi), requires_grad=True)  # (3, 2, 3, 4): batch of 2
    K = torch.tensor(np.stack([wide_K(4, 3, 60), wide_K(4, 3, 80)]))
    eta = torch.tensor([1.5, 2.0], dtype=torch.float64).view(2, 1, 1)
    outs = pol.normal_priors(S, eta, K=K)
    assert all(o.shape == (2, 3, 4, 3) for o in outs)
    for o in outs:
        np.testing.assert_allclose(torch.linalg.norm(o, dim=-1).detach(), 1.0, atol=1e-12)
    S_small = S.detach()[:, :, :1, :2].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda s: pol.normal_priors(s, 1.5), (S_small,))


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_flat_pixel_arrays_without_K(backend):
    """Without K the pixel layout is free: (3, N) Stokes and (N, 3) normals give the image results."""
    rng = np.random.default_rng(5)
    S_img = synth_stokes(rng.uniform(0.02, 0.35, (3, 4)), rng.uniform(0.0, np.pi, (3, 4)))  # (3, 3, 4)
    as_in = (lambda a: torch.tensor(a)) if backend == "torch" else (lambda a: a)
    img = pol.normal_priors(as_in(S_img), 1.5, return_valid=True)
    flat = pol.normal_priors(as_in(S_img.reshape(3, -1)), 1.5, return_valid=True)
    one = pol.normal_priors(as_in(S_img[:, 2, 1]), 1.5, return_valid=True)
    for a, b, c in zip(img, flat, one, strict=True):
        a, b, c = np.asarray(a), np.asarray(b), np.asarray(c)
        np.testing.assert_array_equal(a.reshape(b.shape), b)
        np.testing.assert_array_equal(a[2, 1], c)
    n_img = np.asarray(img[0])
    inv_img = pol.inverse_model(as_in(n_img), 1.5)
    inv_flat = pol.inverse_model(as_in(n_img.reshape(-1, 3)), 1.5)
    inv_one = pol.inverse_model(as_in(n_img[2, 1]), 1.5)
    for a, b, c in zip(inv_img, inv_flat, inv_one, strict=True):
        np.testing.assert_array_equal(np.asarray(a).reshape(-1), np.asarray(b))
        np.testing.assert_array_equal(np.asarray(a)[2, 1], np.asarray(c))
    # with K the pixel grid is needed, and a flat array says so
    K = wide_K(4, 3, 60)
    with pytest.raises(ValueError, match="with K"):
        pol.normal_priors(as_in(S_img.reshape(3, -1)), 1.5, K=K)
    with pytest.raises(ValueError, match="with K"):
        pol.inverse_model(as_in(n_img.reshape(-1, 3)), 1.5, K=K)


def test_priors_bad_input_and_invalid_mask():
    with pytest.raises(ValueError, match="eta"):
        pol.normal_priors(np.ones((3, 4, 4)), 1.0)
    with pytest.raises(ValueError, match="S"):
        pol.normal_priors(np.ones((5, 4, 4)), 1.5)
    with pytest.raises(ValueError, match="K"):
        pol.normal_priors(np.ones((3, 4, 4)), 1.5, K=np.eye(2))
    S = synth_stokes(np.full((2, 2), 0.2), np.full((2, 2), 0.3))
    S[:, 0, 0] = np.nan
    S[0, 0, 1] = 0.0  # dark
    S[1:, 1, 0] *= 10  # DoLP 2: unphysical
    n_d, n_s1, n_s2, valid = pol.normal_priors(S, 1.5, return_valid=True)
    assert valid.tolist() == [[False, False], [False, True]]
    for o in (n_d, n_s1, n_s2):
        assert np.all(np.isfinite(o))
