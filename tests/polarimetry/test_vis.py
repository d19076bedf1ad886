"""Visualisation: dtypes and shapes, AoLP hue periodicity, DoLP weighting, colormap ranges, tone map
against colour-science's sRGB encoding, contact-sheet layout."""

import math

import numpy as np
import pytest

from polarimetry.vis import (
    aolp_to_rgb,
    contact_sheet,
    dolp_to_rgb,
    mask_to_rgb,
    normals_to_rgb,
    signed_to_rgb,
    tonemap_srgb8,
)


def _is_rgb8(img, H, W):
    return isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.shape == (H, W, 3)


def _dist(a, b):
    return float(np.abs(a.astype(int) - b.astype(int)).max())


def test_aolp_hue_is_periodic_in_pi():
    a = np.array([[0.0, math.pi - 1e-6, math.pi / 2, math.pi, -math.pi / 2, math.pi / 4]])
    rgb = aolp_to_rgb(a)
    assert _is_rgb8(rgb, 1, 6)
    assert _dist(rgb[0, 0], rgb[0, 1]) <= 1  # 0 and pi - tiny: same colour
    assert _dist(rgb[0, 0], rgb[0, 3]) == 0  # pi wraps to 0
    assert _dist(rgb[0, 2], rgb[0, 4]) == 0  # -pi/2 == pi/2 (mod pi)
    assert _dist(rgb[0, 0], rgb[0, 2]) >= 200  # orthogonal polarisation: opposite hue
    assert len({tuple(rgb[0, i]) for i in (0, 2, 5)}) == 3
    assert rgb[0, 0].tolist() == [255, 0, 0]  # AoLP 0 is red; full saturation and value


def test_aolp_dolp_weighting_darkens_unpolarised():
    a = np.full((2, 3), 0.7)
    d = np.array([[0.0, 0.5, 1.0], [0.25, 2.0, np.nan]])
    rgb = aolp_to_rgb(a, d)
    assert _is_rgb8(rgb, 2, 3)
    v = rgb.max(axis=-1).astype(int)  # HSV value
    assert v[0, 0] == 0 and v[0, 2] == 255 and abs(v[0, 1] - 128) <= 1 and abs(v[1, 0] - 64) <= 1
    assert v[1, 1] == 255 and rgb[1, 2].tolist() == [0, 0, 0]  # clipped; NaN -> black
    # same hue at every brightness
    h = rgb[0, 1].astype(float) / max(1, rgb[0, 1].max())
    np.testing.assert_allclose(h, rgb[0, 2] / 255.0, atol=0.02)
    # dolp_max rescales
    assert aolp_to_rgb(a, d, dolp_max=0.5)[0, 1].max() == 255
    with pytest.raises(ValueError, match="dolp"):
        aolp_to_rgb(a, np.zeros((3, 3)))


def test_dolp_colormap_monotone_and_clipped():
    d = np.linspace(0, 1, 11)[None]
    rgb = dolp_to_rgb(d)
    assert _is_rgb8(rgb, 1, 11)
    # viridis brightens monotonically
    lum = rgb.astype(float) @ np.array([0.2126, 0.7152, 0.0722])
    assert np.all(np.diff(lum[0]) > 0)
    np.testing.assert_array_equal(dolp_to_rgb(np.array([[1.5, -1.0]])), rgb[:, [10, 0]])
    assert _dist(dolp_to_rgb(d, vmax=0.5)[0, 5], rgb[0, 10]) == 0


def test_signed_diverging_symmetric():
    x = np.array([[-2.0, -1.0, 0.0, 1.0, 2.0]])
    rgb = signed_to_rgb(x)
    assert _is_rgb8(rgb, 1, 5)
    r, g, b = rgb[0].astype(int).T
    assert b[0] > r[0] and r[4] > b[4]  # negative blue, positive red (RdBu_r)
    assert abs(r[2] - b[2]) < 20 and min(rgb[0, 2]) > 200  # zero is near white
    # symmetric range: +v and -v are equally far from the centre colour
    assert abs(_dist(rgb[0, 0], rgb[0, 2]) - _dist(rgb[0, 4], rgb[0, 2])) < 40
    # explicit vmax clips
    np.testing.assert_array_equal(signed_to_rgb(x, vmax=1.0)[0, 0], signed_to_rgb(x, vmax=1.0)[0, 1])
    assert signed_to_rgb(np.zeros((2, 2))).shape == (2, 2, 3)


def test_normals_to_rgb():
    n = np.zeros((2, 2, 3))
    n[0, 0] = (0, 0, -1)  # facing the camera
    n[0, 1] = (1, 0, 0)
    n[1, 0] = (np.nan, 0, 0)
    rgb = normals_to_rgb(n)
    assert _is_rgb8(rgb, 2, 2)
    assert rgb[0, 0].tolist() == [128, 128, 0]
    assert rgb[0, 1].tolist() == [255, 128, 128]
    assert rgb[1, 0].tolist() == [0, 0, 0] and rgb[1, 1].tolist() == [0, 0, 0]
    with pytest.raises(ValueError, match="n"):
        normals_to_rgb(np.zeros((2, 2)))


def test_mask_to_rgb_distinct_labels():
    lab = np.arange(12).reshape(3, 4)
    rgb = mask_to_rgb(lab)
    assert _is_rgb8(rgb, 3, 4)
    assert rgb[0, 0].tolist() == [0, 0, 0]
    colours = {tuple(c) for c in rgb.reshape(-1, 3)[1:]}
    assert len(colours) == 11 and (0, 0, 0) not in colours
    assert mask_to_rgb(lab > 5)[2, 3].tolist() == rgb[0, 1].tolist()  # True == label 1
    with pytest.raises(ValueError, match="labels"):
        mask_to_rgb(np.zeros((2, 2), np.float32))


def test_tonemap_matches_colour_science():
    import colour

    x = np.linspace(0, 1, 64).reshape(4, 16)
    rgb = np.stack([x, x**2, x**0.5], axis=-1)
    out = tonemap_srgb8(rgb)
    assert _is_rgb8(out, 4, 16)
    ref = np.round(np.clip(colour.models.eotf_inverse_sRGB(rgb), 0, 1) * 255)
    assert np.abs(out.astype(int) - ref).max() <= 1
    assert out[0, 0].tolist() == [0, 0, 0] and out[-1, -1].tolist() == [255, 255, 255]
    # exposure, clipping, gray input, NaN -> black
    np.testing.assert_array_equal(tonemap_srgb8(rgb * 0.5, exposure=2.0), out)
    g = tonemap_srgb8(np.array([[0.18, 5.0, -1.0, np.nan]]))
    assert g.shape == (1, 4, 3) and g[0, 1].tolist() == [255] * 3 and g[0, 2].tolist() == [0] * 3
    assert g[0, 3].tolist() == [0] * 3 and abs(int(g[0, 0, 0]) - 118) <= 1  # 18 % grey -> sRGB 118


def test_contact_sheet_layout_and_labels():
    a = np.full((10, 20, 3), 200, np.uint8)
    b = np.full((16, 12), 90, np.uint8)  # gray, different size
    c = np.zeros((10, 20, 3), np.uint8)
    sheet = contact_sheet([("alpha", a), ("b", b), ("c", c)], columns=2, pad=2)
    assert sheet.dtype == np.uint8 and sheet.ndim == 3 and sheet.shape[2] == 3
    cell_w = 20
    assert sheet.shape[1] == 2 * (cell_w + 2) + 2
    label_h = (sheet.shape[0] - 2) // 2 - 16 - 2  # two rows of (label + cell_h 16 + pad)
    assert label_h > 5 and sheet.shape[0] == 2 * (16 + label_h + 2) + 2
    # tiles placed under their label strips
    y0 = 2 + label_h
    assert np.all(sheet[y0 : y0 + 10, 2:22] == 200)
    assert np.all(sheet[y0 : y0 + 16, 24:36] == 90)
    # a label was drawn: bright text pixels inside the first strip
    strip = sheet[2 : 2 + label_h, 2:22]
    assert strip.max() > 200 and (strip == 40).any()
    with pytest.raises(ValueError, match=r"tiles\[1\]"):
        contact_sheet([("a", a), ("bad", a.astype(np.float32))])
    with pytest.raises(ValueError, match="tiles"):
        contact_sheet([])
    with pytest.raises(ValueError, match="columns"):
        contact_sheet([("a", a)], columns=0)


def test_bad_shapes():
    with pytest.raises(ValueError, match="aolp"):
        aolp_to_rgb(np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="dolp"):
        dolp_to_rgb(np.zeros(3))
    with pytest.raises(ValueError, match="linear_rgb"):
        tonemap_srgb8(np.zeros((2, 2, 2)))
