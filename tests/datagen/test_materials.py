"""datagen.materials: every preset renders in Mitsuba's polarised variant, and the polarising /
depolarising classification agrees with what Mitsuba actually renders (DoLP of a sphere)."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from datagen.materials import (
    MATERIAL_PRESETS,
    MITSUBA_CONDUCTORS,
    MaterialError,
    material_bsdf,
    material_info,
    resolve_material,
)
from datagen.mitsuba_scene import _to_mitsuba

VARIANT = "llvm_ad_spectral_polarized"


@pytest.fixture(scope="module")
def mi():
    import mitsuba

    mitsuba.set_variant(VARIANT)
    return mitsuba


def _sphere_dolp(mi, bsdf: dict, res: int = 16, spp: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Max DoLP (green channel) over a sphere lit by a bright-sky / dark-ground envmap; S0 image."""
    env = np.concatenate([np.full((8, 32, 3), 2.0, np.float32), np.full((8, 32, 3), 0.2, np.float32)])
    scene = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "stokes", "integrator": {"type": "path", "max_depth": 4}},
            "sensor": {
                "type": "perspective",
                "fov": 30,
                "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0]),
                "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}},
                "sampler": {"type": "independent", "sample_count": spp},
            },
            "emitter": {"type": "envmap", "bitmap": mi.Bitmap(env)},
            "obj": {"type": "sphere", "bsdf": _to_mitsuba(bsdf)},
        }
    )
    mi.render(scene, seed=3)
    bmp = scene.sensors()[0].film().bitmap()
    a = np.array(bmp)
    ch = {f.name: a[..., i] for i, f in enumerate(bmp.struct_())}
    S0, S1, S2 = ch["S0.G"], ch["S1.G"], ch["S2.G"]
    assert all(np.all(np.isfinite(v)) for v in ch.values())
    return np.sqrt(S1**2 + S2**2) / np.maximum(S0, 1e-6), S0


def test_every_preset_renders_and_classification_matches_mitsuba(mi):
    """Polarising presets show polarisation (DoLP > 0.02 somewhere); depolarising ones exactly none."""
    for name in MATERIAL_PRESETS:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m = resolve_material({"preset": name, "allow_depolarising": True})
        bsdf, info = material_bsdf({"preset": name, "allow_depolarising": True}, np.random.default_rng(0))
        mi.load_dict(_to_mitsuba(bsdf))  # the BSDF alone loads too
        dolp, S0 = _sphere_dolp(mi, bsdf)
        assert S0.max() > 0.1, name
        if m.polarising:
            assert dolp.max() > 0.02, f"{name}: classified polarising but rendered DoLP {dolp.max():.4f}"
        else:
            assert dolp.max() < 1e-4, f"{name}: classified depolarising but rendered DoLP {dolp.max():.4f}"
        assert info["polarising"] == m.polarising and info["type"] == m.mitsuba_type


def test_conductor_names_are_mitsuba_presets(mi):
    for name in MITSUBA_CONDUCTORS:
        mi.load_dict({"type": "conductor", "material": name})
    with pytest.raises(RuntimeError):
        mi.load_dict({"type": "conductor", "material": "Fe"})  # why steel uses Cr


def test_smooth_vs_rough_types():
    rng = np.random.default_rng(0)
    assert material_bsdf({"preset": "chrome"}, rng)[0]["bsdf"]["type"] == "conductor"
    b, info = material_bsdf({"preset": "steel"}, rng)
    assert b["bsdf"]["type"] == "roughconductor" and b["bsdf"]["material"] == "Cr"
    assert 0.03 <= info["roughness"] <= 0.10
    assert material_bsdf({"preset": "glass"}, rng)[0]["type"] == "dielectric"
    assert (
        material_bsdf({"preset": "brushed_aluminium", "roughness": 0.0}, rng)[0]["bsdf"]["type"]
        == "conductor"
    )


def test_draws_are_deterministic_and_inside_ranges():
    cfg = {
        "preset": "ceramic",
        "roughness": [0.02, 0.06],
        "color": {"rgb": [[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]]},
    }
    a = [material_bsdf(cfg, np.random.default_rng(5)) for _ in range(2)]
    assert a[0] == a[1]
    assert material_bsdf(cfg, np.random.default_rng(6)) != a[0]
    rng = np.random.default_rng(1)
    for _ in range(200):
        bsdf, info = material_bsdf(cfg, rng)
        assert 0.02 <= info["roughness"] <= 0.06 and info["ior"] == 1.5
        c = np.array(info["color"])
        assert np.all(c >= [0.1, 0.2, 0.3]) and np.all(c <= [0.4, 0.5, 0.6])
        assert bsdf["bsdf"]["diffuse_reflectance"]["value"] == info["color"]
    hsv = {"preset": "plastic_matte", "color": {"hsv": [[120, 1, 0.5], [120, 1, 0.5]]}}
    assert np.allclose(material_bsdf(hsv, rng)[1]["color"], [0, 0.5, 0])  # pure green at value 0.5


def test_errors_and_opt_in():
    with pytest.raises(MaterialError, match=r"^m\.preset: unknown preset 'alumnium'"):
        resolve_material({"preset": "alumnium"}, "m")
    with pytest.raises(MaterialError, match=r"^m: preset 'glass' renders as Mitsuba 'roughdielectric'"):
        resolve_material({"preset": "glass", "roughness": [0.0, 0.1]}, "m")
    with pytest.raises(MaterialError, match=r"^m\.color: not used by preset 'gold'"):
        resolve_material({"preset": "gold", "color": {"rgb": [1, 1, 0]}}, "m")
    with pytest.raises(MaterialError, match=r"^m\.conductor: unknown Mitsuba conductor 'Fe'"):
        resolve_material({"preset": "steel", "conductor": "Fe"}, "m")
    with pytest.raises(MaterialError, match=r"^m\.roughness: pplastic needs"):
        resolve_material({"preset": "ceramic", "roughness": 0.0}, "m")
    with pytest.warns(UserWarning, match="depolarises"):
        r = resolve_material({"preset": "frosted_glass", "allow_depolarising": True}, "m")
    assert r.mitsuba_type == "roughdielectric" and not r.polarising


def test_material_info_is_the_distribution():
    info = material_info({"preset": "plastic_glossy"})
    json.dumps(info)
    assert info == {
        "type": "pplastic",
        "preset": "plastic_glossy",
        "polarising": True,
        "roughness": [0.02, 0.08],
        "ior": [1.45, 1.55],
        "color_hsv": [[0.0, 0.2, 0.2], [360.0, 0.9, 0.9]],
    }
    assert material_info({"preset": "polished_aluminium"})["conductor"] == "Al"
