"""Object symmetries from BOP ``models_info.json`` entries.

``symmetries_discrete``: a list of flattened row-major 4x4 transforms (t in mm) of the model frame.
``symmetries_continuous``: a list of ``{"axis": [x, y, z], "offset": [x, y, z] mm}`` rotations about an
axis through ``offset``. Continuous symmetries are discretised as bop_toolkit's
``get_symmetry_transformations`` does: ceil(pi / max_sym_disc_step) equal steps over 360 degrees, so the
model point furthest from the axis (at most half a diameter away) moves at most max_sym_disc_step
diameters between neighbouring rotations; each continuous step is composed after each discrete one
(identity included): S = C * D, i.e. R = R_C R_D, t = R_C t_D + t_C.
"""

from __future__ import annotations

import numpy as np

SYMMETRY_KEYS = ("symmetries_discrete", "symmetries_continuous")


def is_symmetric(model_info: dict) -> bool:
    """True iff the entry lists at least one discrete or continuous symmetry (an empty list is none)."""
    return any(len(model_info.get(k) or []) > 0 for k in SYMMETRY_KEYS)


def axis_angle_matrix(axis, angle_rad: float) -> np.ndarray:
    """Rotation by ``angle_rad`` about ``axis`` (normalised here; right-hand rule), Rodrigues' formula.

    Shape: axis (3,) -> (3, 3).
    """
    a = np.asarray(axis, dtype=np.float64).reshape(3)
    n = np.linalg.norm(a)
    if not (np.isfinite(n) and n > 0):
        raise ValueError(f"symmetry axis must be a non-zero finite vector, got {a.tolist()}")
    a = a / n
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle_rad) * K + (1.0 - np.cos(angle_rad)) * (K @ K)


def symmetry_transforms(model_info: dict, max_sym_disc_step: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """All symmetry transforms of a model (identity first), in the model frame, t in mm.

    Shape: -> (sym_R (S, 3, 3), sym_t (S, 3)) float64.
    """
    disc_R, disc_t = [np.eye(3)], [np.zeros(3)]
    for k, sym in enumerate(model_info.get("symmetries_discrete") or []):
        m = np.asarray(sym, dtype=np.float64)
        if m.size != 16:
            raise ValueError(f"symmetries_discrete[{k}]: expected 16 values (flattened 4x4), got {m.size}")
        m = m.reshape(4, 4)
        disc_R.append(m[:3, :3])
        disc_t.append(m[:3, 3])

    cont_R, cont_t = [], []
    for k, sym in enumerate(model_info.get("symmetries_continuous") or []):
        try:
            axis = np.asarray(sym["axis"], dtype=np.float64).reshape(3)
            offset = np.asarray(sym["offset"], dtype=np.float64).reshape(3)
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"symmetries_continuous[{k}]: needs 'axis' and 'offset' with 3 values") from e
        n_steps = int(np.ceil(np.pi / max_sym_disc_step))
        for i in range(n_steps):
            R = axis_angle_matrix(axis, i * 2.0 * np.pi / n_steps)
            cont_R.append(R)
            cont_t.append(offset - R @ offset)  # rotation about the axis through `offset`

    if not cont_R:
        return np.stack(disc_R), np.stack(disc_t)
    Rs, ts = [], []
    for R_d, t_d in zip(disc_R, disc_t):
        for R_c, t_c in zip(cont_R, cont_t):
            Rs.append(R_c @ R_d)
            ts.append(R_c @ t_d + t_c)
    return np.stack(Rs), np.stack(ts)
