"""Rendered polarisation vs the project's own physics (Fresnel + per-ray frames) on GT normals.

Reflection is isolated (smooth dielectric, max_depth = 2: refracted paths end inside the sphere) and
lit by a constant white environment, so every pixel's Stokes is the Fresnel reflection of
unpolarised light about its own normal: DoP = rho_specular(theta), AoLP = azimuth + 90 deg in the
pixel's ray frame. Rendered values integrate over the pixel while GT is cast at its centre, so the
comparison excludes the silhouette pixels (normal varies fastest) and grazing zeniths.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.ndimage import binary_erosion

import polarimetry as pol
from datagen.render import render_frame, stokes_violation_rate, validate_render
from datagen.spec import InstanceSpec
from polarimetry.spectral import stokes_srgb_to_camera

from .render_scenes import (
    BLACK_PPLASTIC_15,
    DIELECTRIC_15,
    frame_spec,
    intrinsics,
    look_at_cv,
    pose,
    sphere_ply,
)

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def _angle_err(a, b):
    d = np.mod(a - b, math.pi)
    return np.minimum(d, math.pi - d)


def _sphere_render(tmp_path, bsdf, *, width, fov_deg, centre_cam, spp=16, max_depth=2, camera=None):
    """A 40 mm sphere at ``centre_cam`` (camera frame, metres) seen by a camera at the world origin."""
    ply = sphere_ply(tmp_path)
    T_wc = look_at_cv([0, 0, 0], [0, 1, 0])  # camera looks along world +y
    T_wo = pose(t=T_wc[:3, :3] @ np.asarray(centre_cam, float) + T_wc[:3, 3])
    K = intrinsics(width, width, fov_deg)
    inst = [InstanceSpec(obj_id=1, mesh_path=str(ply), T_world_obj=T_wo, bsdf=bsdf)]
    spec = frame_spec(inst, T_wc, K, width, width, spp=spp, max_depth=max_depth)
    kw = {} if camera is None else {"camera": camera}
    return spec, render_frame(spec, **kw)


def _interior(render, K, max_zenith_deg=65.0):
    m = binary_erosion(render.visib_index == 0, iterations=2)
    inv, valid = pol.inverse_model(render.normals_cam, 1.5, K, return_valid=True)
    d = pol.ray_frames(K, *m.shape).d
    zen = np.degrees(np.arccos(np.clip(-(render.normals_cam * d).sum(-1), -1, 1)))
    return m & valid & (zen <= max_zenith_deg) & (render.stokes[0].sum(-1) > 0), inv


@pytest.mark.parametrize("material", ["black_pplastic", "dielectric_depth2"])
@pytest.mark.parametrize(
    "name,fov,centre",
    [("on_axis", 30.0, (0.0, 0.0, 0.17)), ("off_axis_wide", 90.0, (0.045, 0.03, 0.1))],
)
def test_specular_dop_and_aolp_match_fresnel_in_ray_frames(tmp_path, material, name, fov, centre):
    # dielectric: Mitsuba picks reflection with probability R ~ 4-10 %, so at 16 spp a pixel's few
    # reflected samples sit anywhere in it -> noisier DoP than the always-reflecting black pplastic
    bsdf, max_depth, dop_tol = {
        "black_pplastic": (BLACK_PPLASTIC_15, 8, 0.01),
        "dielectric_depth2": (DIELECTRIC_15, 2, 0.02),
    }[material]
    spec, r = _sphere_render(tmp_path, bsdf, width=96, fov_deg=fov, centre_cam=centre, max_depth=max_depth)
    K = spec.camera.K
    if name == "off_axis_wide":  # the sphere's centre is > 15 deg off the optical axis
        assert math.degrees(math.atan(math.hypot(centre[0], centre[1]) / centre[2])) > 15
    m, inv = _interior(r, K)
    assert m.sum() > 300
    S = r.stokes.sum(-1)  # constant eta: every colour channel has the same polarisation
    rho, phi = pol.dolp(S[:3], 0), pol.aolp(S[:3], 0)
    dop_err = np.abs(rho - inv.rho_s)[m]
    pm = m & (rho > 0.05)
    aolp_err = np.degrees(_angle_err(phi, inv.aolp_s))[pm]
    assert pm.sum() > 200
    assert dop_err.mean() <= dop_tol, dop_err.mean()
    assert aolp_err.mean() <= 1.0, aolp_err.mean()
    # the same pixels with the image-plane (orthographic) frame instead of the ray frames: the
    # per-ray frame matters off axis, and the check notices a wrong frame
    inv_ortho = pol.inverse_model(r.normals_cam, 1.5, None)
    ortho_err = np.degrees(_angle_err(phi, inv_ortho.aolp_s))[pm].mean()
    if name == "off_axis_wide":
        assert ortho_err > 3.0, ortho_err
    # and with the wrong (diffuse) model the AoLP is 90 deg off
    assert np.degrees(_angle_err(phi, inv.aolp_d))[pm].mean() > 80


def test_conductor_aolp_is_azimuth_plus_90(tmp_path):
    bsdf = {"type": "conductor", "eta": 1.2, "k": 2.5}  # a weakly reflecting metal: visible DoLP
    spec, r = _sphere_render(tmp_path, bsdf, width=64, fov_deg=60.0, centre_cam=(0.03, 0.02, 0.12), spp=8)
    K = spec.camera.K
    m, inv = _interior(r, K, max_zenith_deg=80.0)
    S = r.stokes.sum(-1)
    rho, phi = pol.dolp(S[:3], 0), pol.aolp(S[:3], 0)
    pm = m & (rho > 0.02)
    assert pm.sum() > 200
    err = np.degrees(_angle_err(phi, inv.aolp_s))[pm]
    assert err.mean() <= 1.0, err.mean()
    stats = validate_render(r, spec, [1.5], ["conductor"])
    assert stats["ok"] and stats["aolp_agree_fraction"] > 0.95, stats


def _pplastic_sphere(tmp_path, rgb, *, spp, max_depth, camera=None):
    """A rough (alpha 0.05) pplastic sphere of diffuse colour ``rgb``, on axis, 48 px at 40 deg."""
    bsdf = {"type": "pplastic", "diffuse_reflectance": {"type": "rgb", "value": list(rgb)}, "alpha": 0.05}
    return _sphere_render(
        tmp_path,
        bsdf,
        width=48,
        fov_deg=40.0,
        centre_cam=(0, 0, 0.15),
        spp=spp,
        max_depth=max_depth,
        camera=camera,
    )


def test_validate_render_passes_pplastic_and_catches_wrong_normals(tmp_path):
    spec, r = _pplastic_sphere(tmp_path, (0.3, 0.3, 0.3), spp=8, max_depth=4)
    stats = validate_render(r, spec, [1.5], ["pplastic"])
    assert stats["ok"] and stats["aolp_agree_fraction"] > 0.9 and stats["aolp_checked_px"] > 100, stats
    # GT normals rotated 45 deg about the optical axis no longer explain the AoLP
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    n = r.normals_cam @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float32).T
    r.normals_cam = n
    bad = validate_render(r, spec, [1.5], ["pplastic"])
    assert not bad["ok"] and bad["aolp_agree_fraction"] < 0.5, bad
    r.normals_cam = n @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]], dtype=np.float32).T  # rotated back
    assert validate_render(r, spec, [1.5], ["pplastic"])["ok"]
    r.stokes[0, 0, 0, 0] = np.nan
    nan = validate_render(r, spec, [1.5], ["pplastic"])
    assert not nan["ok"] and not nan["finite"]


def test_saturated_red_pplastic_violates_stokes_in_srgb_not_in_camera_rgb(tmp_path):
    spec, r = _pplastic_sphere(tmp_path, (1.0, 0.0, 0.0), spp=16, max_depth=8, camera="srgb")
    m = r.visib_index == 0
    tol = 1e-4 * np.percentile(r.stokes[0][m], 99)
    before = stokes_violation_rate(r.stokes, m, tol)
    after = stokes_violation_rate(stokes_srgb_to_camera(r.stokes), m, tol)
    assert before > 0.02, before  # measured 10 % of pixel-channels
    assert after == 0.0, after
