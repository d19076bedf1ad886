"""Template banks (``training.templates.render_bank``) kept on disk, so that ``predict --rotation
template`` ray casts each object's 10 800 views once per machine, not on every run.

An entry is named by the SHA-256 of everything the bank depends on: the mesh (vertices, faces, the
PLY's normals), the diameter, the view grid, the template size, the bank's geometry constants, the
file format and the Mitsuba version that ray cast it. So a changed model or setting renders a new
entry and never reads a stale one. Entries live under ``polar6d.cache.cache_root() / "template_banks"``
(``$POLAR6D_CACHE_DIR``, else ``~/.cache/polar6d``): not in the dataset or run folder, which other
commands treat as read only. Size: the mask as bits and the normals of the hit pixels only, float32
(5-30 MB per object at the default 300 x 36 views of 32 x 32 px; 91 MB for the six built-in
objects). A damaged entry is rendered again with a warning and replaced; a read-only cache folder
only costs the render.
"""

from __future__ import annotations

import hashlib
import warnings
from pathlib import Path

import numpy as np

from polar6d.cache import cache_root, store_npz

from . import templates
from .templates import TemplateBank, render_bank

__all__ = ["bank_cache_dir", "bank_key", "cached_bank", "load_bank", "save_bank"]

BANK_FORMAT = 1  # bump when the stored layout or the bank's rendering changes


def bank_cache_dir() -> Path:
    return cache_root() / "template_banks"


def bank_key(vertices_mm, faces, vertex_normals, diameter_mm: float, n_views: int, n_inplane: int, size: int):
    """Hex SHA-256 of every input of ``render_bank`` and of what else fixes its output."""
    import mitsuba

    h = hashlib.sha256()
    for a, dtype in ((vertices_mm, np.float64), (faces, np.int64), (vertex_normals, np.float64)):
        a = np.ascontiguousarray(a, dtype)
        h.update(repr(a.shape).encode())
        h.update(a.tobytes())
    consts = (templates.BANK_FILL, templates.BANK_DEPTH_DIAMETERS, BANK_FORMAT, mitsuba.__version__)
    h.update(repr((float(diameter_mm), int(n_views), int(n_inplane), int(size), consts)).encode())
    return h.hexdigest()


def save_bank(path: Path, bank: TemplateBank) -> bool:
    """Store ``bank`` at ``path`` (atomic; False where the folder cannot be written)."""
    N, P = bank.mask.shape
    hit = bank.mask > 0.5
    return store_npz(
        path,
        R_allo=bank.R_allo,
        mask_bits=np.packbits(hit, axis=1),
        normals_hit=bank.normals.reshape(N, P, 3)[hit],
        offset_px=bank.offset_px,
        scalars=np.array([bank.f_px, bank.z0_mm, bank.size, N], np.float64),
    )


def load_bank(path: Path) -> TemplateBank:
    """Read a bank written by ``save_bank``. Raises ValueError naming the file if it is inconsistent
    (and OSError / zipfile errors if it cannot be read)."""
    with np.load(path) as z:
        keys = ("R_allo", "mask_bits", "normals_hit", "offset_px", "scalars")
        R, bits, n_hit, off, sc = (z[k] for k in keys)
    f_px, z0_mm, size, N = float(sc[0]), float(sc[1]), int(sc[2]), int(sc[3])
    P = size * size
    if R.shape != (N, 3, 3) or bits.shape != (N, (P + 7) // 8) or off.shape != (N, 2):
        raise ValueError(f"{path}: inconsistent template bank (shapes)")
    hit = np.unpackbits(bits, axis=1, count=P).astype(bool)
    if n_hit.shape != (int(hit.sum()), 3) or not (np.isfinite(n_hit).all() and np.isfinite(R).all()):
        raise ValueError(f"{path}: inconsistent template bank (normals)")
    normals = np.zeros((N, P, 3), np.float32)
    normals[hit] = n_hit
    return TemplateBank(R, hit.astype(np.float32), normals.reshape(N, 3 * P), off, f_px, z0_mm, size)


def cached_bank(
    vertices_mm,
    faces,
    vertex_normals,
    diameter_mm: float,
    n_views: int = templates.DEFAULT_VIEWS[0],
    n_inplane: int = templates.DEFAULT_VIEWS[1],
    size: int = 32,
    cache: bool = True,
) -> TemplateBank:
    """``render_bank``'s bank of one object, read from the cache where an entry exists (module
    docstring); ``cache=False`` renders and stores nothing."""
    args = (vertices_mm, faces, vertex_normals, diameter_mm, n_views, n_inplane, size)
    if not cache:
        return render_bank(*args)
    path = bank_cache_dir() / f"{bank_key(*args)}.npz"
    if path.exists():
        try:
            return load_bank(path)
        except Exception as e:  # noqa: BLE001 - any damage: render again and replace the entry
            warnings.warn(
                f"{path}: damaged template-bank cache entry ({e}); rendering it again",
                stacklevel=2,
            )
    bank = render_bank(*args)
    save_bank(path, bank)
    return bank
