"""training.template_cache: a stored bank reads back bit for bit, is read instead of ray cast, is keyed by
everything it depends on, and a damaged entry is rendered again."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("mitsuba")
trimesh = pytest.importorskip("trimesh")

from training import template_cache  # noqa: E402
from training.template_cache import bank_key, cached_bank, load_bank, save_bank  # noqa: E402
from training.templates import render_bank  # noqa: E402

VIEWS = (12, 4)
SIZE = 16


@pytest.fixture(scope="module")
def mesh():
    """A box with a smaller box on one side: no symmetry, a few hundred hit pixels per view."""
    m = trimesh.util.concatenate(
        [trimesh.creation.box(extents=(40.0, 30.0, 60.0)), trimesh.creation.box(extents=(10.0, 10.0, 20.0))]
    )
    m.vertices[-8:] += (25.0, 0.0, 10.0)
    return np.asarray(m.vertices), np.asarray(m.faces), np.asarray(m.vertex_normals), 80.0


@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("POLAR6D_CACHE_DIR", str(tmp_path))
    return tmp_path / "template_banks"


def _assert_same(a, b):
    for name in a._fields:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, name
            np.testing.assert_array_equal(x, y, err_msg=name)
        else:
            assert x == y, name


def test_saved_bank_reads_back_bit_for_bit(mesh, tmp_path):
    bank = render_bank(*mesh, *VIEWS, size=SIZE)
    assert 0 < bank.mask.mean() < 1  # the views hit the object and miss around it
    path = tmp_path / "b.npz"
    assert save_bank(path, bank)
    _assert_same(load_bank(path), bank)
    # stored smaller than the dense arrays: bits for the mask, normals of hit pixels only
    assert path.stat().st_size < 0.6 * (bank.mask.nbytes + bank.normals.nbytes)


def test_second_call_reads_the_entry_instead_of_ray_casting(mesh, cache_dir, monkeypatch):
    first = cached_bank(*mesh, *VIEWS, size=SIZE)
    entries = list(cache_dir.glob("*.npz"))
    assert len(entries) == 1 and not list(cache_dir.glob(".*"))  # no temporary file left

    def no_render(*a, **k):
        raise AssertionError("ray cast although the entry exists")

    monkeypatch.setattr(template_cache, "render_bank", no_render)
    _assert_same(cached_bank(*mesh, *VIEWS, size=SIZE), first)
    with pytest.raises(AssertionError, match="ray cast"):  # and cache=False does ray cast
        cached_bank(*mesh, *VIEWS, size=SIZE, cache=False)


def test_key_covers_mesh_normals_diameter_views_and_size(mesh):
    v, f, n, d = mesh
    k = bank_key(v, f, n, d, *VIEWS, SIZE)
    assert k == bank_key(v.copy(), f.copy(), n.copy(), d, *VIEWS, SIZE)
    v2 = v.copy()
    v2[0, 0] += 1e-3
    n2 = n.copy()
    n2[0] = -n2[0]
    others = {
        bank_key(v2, f, n, d, *VIEWS, SIZE),
        bank_key(v, f[:, ::-1], n, d, *VIEWS, SIZE),
        bank_key(v, f, n2, d, *VIEWS, SIZE),
        bank_key(v, f, n, d * 1.01, *VIEWS, SIZE),
        bank_key(v, f, n, d, 13, 4, SIZE),
        bank_key(v, f, n, d, 12, 5, SIZE),
        bank_key(v, f, n, d, *VIEWS, 24),
    }
    assert k not in others and len(others) == 7


def test_damaged_entry_is_rendered_again_and_replaced(mesh, cache_dir):
    good = cached_bank(*mesh, *VIEWS, size=SIZE)
    (path,) = cache_dir.glob("*.npz")
    path.write_bytes(path.read_bytes()[:1000])  # truncated
    with pytest.warns(UserWarning, match="damaged template-bank cache entry"):
        again = cached_bank(*mesh, *VIEWS, size=SIZE)
    _assert_same(again, good)
    _assert_same(load_bank(path), good)  # the entry was replaced
