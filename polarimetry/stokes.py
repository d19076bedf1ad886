"""Linear Stokes parameters from polariser images and back, DoLP and AoLP.

Convention (docs/conventions.md, "Polarisation"): the polariser angle phi is measured from the ray frame's
x axis towards its y axis (image right -> image down on the optical axis) and
I(phi) = 1/2 (S0 + S1 cos 2phi + S2 sin 2phi); AoLP = 1/2 atan2(S2, S1) mod pi; DoLP = |S12| / S0.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np
import torch

from ._backend import ArrayLike, _needs_grad, from_torch, is_torch, mod_pi, safe_atan2, safe_sqrt, to_torch

__all__ = [
    "stokes_from_intensities",
    "intensities_from_stokes",
    "dolp",
    "aolp",
    "analyser_matrix",
    "aolp_cos_sin",
]


def _check_angles(angles_deg: Sequence[float]) -> np.ndarray:
    a = np.asarray(angles_deg, dtype=np.float64).reshape(-1)
    if a.size < 3:
        raise ValueError(f"angles_deg: need at least 3 polariser angles, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise ValueError("angles_deg: angles must be finite")
    wrapped = np.mod(a, 180.0)
    diff = np.abs(wrapped[:, None] - wrapped[None, :])
    diff = np.minimum(diff, 180.0 - diff)
    np.fill_diagonal(diff, np.inf)
    if np.any(diff < 1e-6):
        raise ValueError(f"angles_deg: repeated polariser angles (mod 180 deg) in {a.tolist()}")
    return a


def analyser_matrix(angles_deg: Sequence[float]) -> np.ndarray:
    """Rows (1/2, 1/2 cos 2phi, 1/2 sin 2phi): intensities = A @ (S0, S1, S2).

    Shape:
        (N, 3) float64 for N angles.
    """
    phi = np.deg2rad(_check_angles(angles_deg))
    return 0.5 * np.stack([np.ones_like(phi), np.cos(2 * phi), np.sin(2 * phi)], axis=1)


def lsq_matrix(angles_deg: Sequence[float]) -> np.ndarray:
    """pinv(analyser_matrix): S = P @ I, exact least squares for well-posed angle sets.

    Checks the angles; cached per angle set (read-only array). Shape: (3, N) float64.
    """
    return _lsq_matrix(tuple(float(a) for a in np.asarray(angles_deg, dtype=np.float64).reshape(-1)))


@functools.lru_cache(maxsize=16)
def _lsq_matrix(angles_deg: tuple[float, ...]) -> np.ndarray:
    P = np.linalg.pinv(analyser_matrix(angles_deg))
    P.flags.writeable = False
    return P


def _component_axis(x: torch.Tensor, axis: int, size: int | Sequence[int], name: str) -> int:
    if x.ndim == 0:
        raise ValueError(f"{name}: expected an array with a component axis, got a scalar")
    ax = axis % x.ndim if -x.ndim <= axis < x.ndim else None
    if ax is None:
        raise ValueError(f"{name}: axis {axis} out of range for shape {tuple(x.shape)}")
    sizes = (size,) if isinstance(size, int) else tuple(size)
    if x.shape[ax] not in sizes:
        raise ValueError(
            f"{name}: axis {axis} has size {x.shape[ax]}, expected {' or '.join(map(str, sizes))}"
        )
    return ax


def stokes_from_intensities(
    I: ArrayLike, angles_deg: Sequence[float], axis: int = 0, *, return_valid: bool = False
):
    """Least-squares linear Stokes vector from N >= 3 polariser images.

    Args:
        I: intensities, the N polariser images stacked on ``axis`` in the order of ``angles_deg``.
        angles_deg: polariser angles in degrees (distinct mod 180).
        axis: the angle axis of ``I`` and the Stokes axis of the result.
        return_valid: also return a mask, False where any intensity is non-finite or negative.

    Returns:
        S with (S0, S1, S2) on ``axis``; non-finite inputs give S = 0 there.

    Shape:
        I (..., N, ...) -> S (..., 3, ...), valid (...) without the component axis.
    """
    pinv = lsq_matrix(angles_deg)
    as_np = not is_torch(I)
    (It,) = to_torch(I)
    ax = _component_axis(It, axis, pinv.shape[1], "I")
    P = torch.tensor(pinv, dtype=It.dtype, device=It.device)  # a copy: the cached array is read-only
    S, valid = stokes_lsq(It, P, ax, return_valid)
    return from_torch((S, valid) if return_valid else S, as_np)


def stokes_lsq(It: torch.Tensor, P: torch.Tensor, ax: int, return_valid: bool):
    """Torch core of ``stokes_from_intensities``: S = P @ I on axis ``ax`` with P = pinv(A) (3, N).

    Returns (S, valid or None); non-finite intensities count as 0 and, in ``valid``, as invalid.
    """
    if torch.compiler.is_compiling():
        return _stokes_lsq_unrolled(It, P, ax, return_valid)
    # one cheap reduction (NaN and inf propagate through a sum) decides whether the elementwise
    # finiteness pass is needed at all; an overflowing sum only costs the exact pass
    all_finite = bool(torch.isfinite(It.sum()))
    finite = torch.isfinite(It) if (return_valid or not all_finite) else None
    if not all_finite:
        It = torch.where(finite, It, torch.zeros_like(It))
    valid = (finite & (It >= 0)).all(dim=ax) if return_valid else None
    S = torch.tensordot(P, It.movedim(ax, 0), dims=1)
    return S.movedim(0, ax).contiguous(), valid


def _stokes_lsq_unrolled(It: torch.Tensor, P: torch.Tensor, ax: int, return_valid: bool):
    """``stokes_lsq`` for torch.compile: the same values, written per angle and per component so
    that everything (finiteness, validity, the N-term sums) fuses into one loop that reads each
    intensity once; no data-dependent branch, no GEMM call (neither would fuse)."""
    Im = It.movedim(ax, 0)
    finite = [torch.isfinite(Im[i]) for i in range(Im.shape[0])]
    Ic = [torch.where(f, Im[i], 0.0) for i, f in enumerate(finite)]
    S = torch.stack([sum(P[k, i] * x for i, x in enumerate(Ic)) for k in range(3)])
    valid = None
    if return_valid:
        valid = finite[0] & (Ic[0] >= 0)
        for f, x in zip(finite[1:], Ic[1:], strict=True):
            valid = valid & f & (x >= 0)
    return S.movedim(0, ax).contiguous(), valid


def intensities_from_stokes(S: ArrayLike, angles_deg: Sequence[float], axis: int = 0):
    """Forward model I(phi) = 1/2 (S0 + S1 cos 2phi + S2 sin 2phi) of an ideal linear analyser.

    S3 (if present on ``axis``) does not reach a linear analyser and is ignored.

    Shape:
        S (..., 3 or 4, ...) -> I (..., N, ...).
    """
    A = analyser_matrix(angles_deg)
    as_np = not is_torch(S)
    (St,) = to_torch(S)
    ax = _component_axis(St, axis, (3, 4), "S")
    M = torch.as_tensor(A, dtype=St.dtype, device=St.device)
    I = torch.tensordot(M, St.movedim(ax, 0)[:3], dims=1).movedim(0, ax).contiguous()
    return from_torch(I, as_np)


def _split(S: torch.Tensor, axis: int, name: str = "S"):
    ax = _component_axis(S, axis, (3, 4), name)
    Sm = S.movedim(ax, 0)
    return Sm[0], Sm[1], Sm[2]


def dolp(S: ArrayLike, axis: int = 0, eps: float = 1e-8, *, return_valid: bool = False):
    """Degree of linear polarisation sqrt(S1^2 + S2^2) / S0.

    Args:
        eps: S0 <= eps (dark pixels) is invalid and gives 0.
        return_valid: also return a mask, False where S0 <= eps, S is non-finite or DoLP > 1.

    Shape:
        S (..., 3 or 4, ...) -> (...) without the component axis.
    """
    as_np = not is_torch(S)
    (St,) = to_torch(S)
    s0, s1, s2 = _split(St, axis)
    r2 = s1 * s1 + s2 * s2
    ok = (s0 > eps) & torch.isfinite(r2) & (s0 < math.inf)
    if _needs_grad(St):  # keep NaN out of the backward pass too
        s0 = torch.where(ok, s0, torch.ones_like(s0))
        r2 = torch.where(ok, r2, torch.zeros_like(r2))
    rho = torch.where(ok, safe_sqrt(r2) / s0, torch.zeros_like(r2))
    if return_valid:
        return from_torch((rho, ok & (rho <= 1.0)), as_np)
    return from_torch(rho, as_np)


def aolp(S: ArrayLike, axis: int = 0, *, return_valid: bool = False):
    """Angle of linear polarisation 1/2 atan2(S2, S1) in radians, in [0, pi).

    Args:
        return_valid: also return a mask, False where S1 = S2 = 0 (undefined) or S is non-finite.

    Shape:
        S (..., 3 or 4, ...) -> (...) without the component axis.
    """
    as_np = not is_torch(S)
    (St,) = to_torch(S)
    _, s1, s2 = _split(St, axis)
    if _needs_grad(St):
        finite = torch.isfinite(s1) & torch.isfinite(s2)
        s1, s2 = torch.where(finite, s1, 0 * s1), torch.where(finite, s2, 0 * s2)
    phi = mod_pi(0.5 * safe_atan2(s2, s1))
    finite = torch.isfinite(phi)  # atan2 propagates NaN; +-inf give finite angles
    phi = torch.where(finite, phi, torch.zeros_like(phi))
    if return_valid:
        ok = finite & torch.isfinite(s1) & torch.isfinite(s2) & ((s1 * s1 + s2 * s2) > 0)
        return from_torch((phi, ok), as_np)
    return from_torch(phi, as_np)


def aolp_cos_sin(s1: torch.Tensor, s2: torch.Tensor):
    """(cos AoLP, sin AoLP) straight from S1, S2 (torch only; no trigonometry, finite gradients).

    With AoLP in [0, pi): sin >= 0, and cos >= 0 exactly when S2 >= 0. Unpolarised pixels get AoLP 0.
    """
    r = safe_sqrt(s1 * s1 + s2 * s2)
    has = r > 0
    c2 = torch.where(has, s1 / torch.where(has, r, torch.ones_like(r)), torch.ones_like(r))
    sign = torch.where(s2 >= 0, torch.ones_like(s2), -torch.ones_like(s2))
    return sign * safe_sqrt(0.5 * (1.0 + c2)), safe_sqrt(0.5 * (1.0 - c2))
