"""Tiny scene configs and a once-per-session generated dataset shared by the generate/reader/check tests."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]
POLAR6D = [sys.executable, "-m", "polar6d"]

# 2 scenes x 2 frames, 48x40 px, 4 spp: a cup (glazed ceramic, pplastic) and a can (aluminium, conductor)
TINY = {
    "dataset": {"name": "tiny", "seed": 7, "splits": {"train": {"scenes": 2, "frames_per_scene": 2}}},
    "objects": [{"obj_id": 1, "name": "cup"}, {"obj_id": 2, "name": "can"}],
    "camera": {"resize": [48, 40], "distance": [0.3, 0.4]},
    "lighting": {"envmap": {"resolution": [96, 192]}},
    "sensor": {"preset": "IMX250MYR"},
    "render": {"spp": 4, "max_depth": 4},
}

_CACHE: dict[str, Path] = {}


def write_config(path: Path, cfg: dict) -> Path:
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


def tiny_config(tmp: Path, **changes) -> Path:
    """TINY with top-level sections replaced by ``changes``, written to tmp/tiny*.yaml."""
    cfg = {**TINY, **changes}
    name = "tiny-" + hashlib.sha1(repr(sorted(changes.items())).encode()).hexdigest()[:8] + ".yaml"
    return write_config(Path(tmp) / name, cfg)


def shared_dataset(tmp_path_factory, workers: int = 2) -> tuple[Path, Path]:
    """(config path, dataset root) of TINY generated once per session with ``workers`` local workers."""
    key = f"tiny-w{workers}"
    if key not in _CACHE:
        from datagen.runner import generate

        base = tmp_path_factory.mktemp(key)
        cfg = write_config(base / "tiny.yaml", TINY)
        generate(cfg, base / "ds", workers=workers, render_threads=1, progress=False)
        _CACHE[key] = cfg
    cfg = _CACHE[key]
    return cfg, cfg.parent / "ds"


def tree_hashes(root: Path) -> dict[str, str]:
    """sha256 of every file under root (hidden ones included), by relative path."""
    out = {}
    for dirpath, _, names in os.walk(root):
        for n in names:
            p = Path(dirpath) / n
            out[p.relative_to(root).as_posix()] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def run_cli(*args: str, timeout: float = 300, **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run(
        [*POLAR6D, *args], capture_output=True, text=True, timeout=timeout, cwd=REPO, env=env, **kw
    )
