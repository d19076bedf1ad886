"""Checks of a validated scene config against this machine and its files, run before generating.

``load_config`` is pure (no file reads beyond the YAML, no machine queries), so a config can be
validated anywhere; ``preflight`` adds what depends on where it runs: every mesh file exists and
loads as a finite triangle mesh, and the render buffers fit in the memory budget. It raises the
same ``ConfigError`` (message starting with the key path) as the schema does.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .config import ConfigError, SceneConfig, camera_intrinsics

# render buffer estimate: film channels (R, G, B, 12 Stokes, weight) x float32 per sample in flight
RENDER_CHANNELS = 16
RENDER_BYTES_PER_VALUE = 4


def physical_ram_bytes() -> int:
    """Total physical memory of this machine (os.sysconf)."""
    return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))


def preflight(cfg: SceneConfig) -> None:
    """Raise ``ConfigError`` if a mesh file is missing or unusable, or the frames do not fit in memory."""
    for i, o in enumerate(cfg.objects):
        if o.mesh is not None:
            _check_mesh(o.mesh, o.unit, f"objects[{i}].mesh")
    _check_render_memory(cfg)


def _check_mesh(mesh: str, unit: str, key_path: str) -> None:
    from .assets import load_mesh_file

    if not Path(mesh).is_file():
        raise ConfigError(f"mesh file not found: {mesh}", key_path)
    try:
        m = load_mesh_file(mesh, unit)
    except Exception as e:  # the mesh loader's own errors: unreadable, empty or non-finite files
        raise ConfigError(str(e) if mesh in str(e) else f"{mesh}: {e}", key_path) from None
    v = np.asarray(m.vertices)
    if v.size == 0 or len(m.faces) == 0:
        raise ConfigError(f"{mesh}: mesh has no triangles", key_path)
    if not np.all(np.isfinite(v)):
        raise ConfigError(f"{mesh}: non-finite vertex coordinates", key_path)


def _check_render_memory(cfg: SceneConfig) -> None:
    _, W, H = camera_intrinsics(cfg.camera)
    need_bytes = W * H * cfg.render.spp * RENDER_CHANNELS * RENDER_BYTES_PER_VALUE
    limit_bytes = (cfg.render.memory_limit_gb or physical_ram_bytes() / 2**30) * 2**30
    if need_bytes > limit_bytes:
        raise ConfigError(
            f"{W}x{H} at {cfg.render.spp} spp needs ~{need_bytes / 2**30:.1f} GiB of render "
            f"buffers (W*H*spp*{RENDER_CHANNELS} channels*{RENDER_BYTES_PER_VALUE} B), more "
            f"than the {limit_bytes / 2**30:.1f} GiB available; lower the resolution or render.spp",
            "camera.resolution",
        )
