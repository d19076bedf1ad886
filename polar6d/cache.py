"""The user's on-disk cache of derived data (stable poses, template banks): one root for all of it.

Entries are pure functions of their inputs (each caller hashes everything the result depends on into
the file name), so a stale entry is never read, and a missing or damaged one is simply recomputed.
Writes are atomic (a temporary file renamed into place), so an interrupted run leaves no half entry.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["cache_root", "store_npz"]


def cache_root() -> Path:
    """``$POLAR6D_CACHE_DIR``, else ``~/.cache/polar6d``."""
    return Path(os.environ.get("POLAR6D_CACHE_DIR") or Path.home() / ".cache" / "polar6d")


def store_npz(path: Path, **arrays: np.ndarray) -> bool:
    """Write ``arrays`` to ``path`` (uncompressed npz) atomically. Returns False where the folder cannot
    be written (a read-only home is fine: the cache is an optimisation)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".npz", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, **arrays)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    except OSError:
        return False
    return True
