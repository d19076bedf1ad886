"""One polarisation frame -> everything the pipeline derives from it, as one (optionally compiled) call.

``frame_features`` is the per-frame composition of the public functions: least-squares Stokes per
colour channel, DoLP and AoLP per channel, and the three normal priors on the colour-mean Stokes.
It calls the same torch cores as ``stokes_from_intensities`` / ``dolp`` / ``aolp`` /
``normal_priors`` (no formula lives here), so its values equal theirs.

``compile=True`` runs that composition through ``torch.compile``: the ~100 elementwise passes of the
eager version fuse into a few loops (3.3-3.7x faster on a 612x512 RGB frame, ``benchmarks/priors.py``).
The first call per input shape / dtype compiles (5 s with a warm inductor cache, up to ~2 min cold on
a 2-core CPU; needs a C++ compiler); later calls reuse the kernels. Argument checks run eagerly
before the compiled regions.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch

from ._backend import ArrayLike, check_eta, from_torch, is_torch, to_torch
from .priors import priors_from_stokes
from .stokes import aolp, dolp, lsq_matrix, stokes_lsq

__all__ = ["FrameFeatures", "frame_features"]


class FrameFeatures(NamedTuple):
    """Per-colour Stokes / DoLP / AoLP and the priors of the colour-mean Stokes of one frame."""

    stokes: torch.Tensor  # (..., 3, H, W[, C]): S0, S1, S2
    dolp: torch.Tensor  # (..., H, W[, C])
    aolp: torch.Tensor  # (..., H, W[, C]) radians in [0, pi)
    n_d: torch.Tensor  # (..., H, W, 3)
    n_s1: torch.Tensor  # (..., H, W, 3)
    n_s2: torch.Tensor  # (..., H, W, 3)
    valid: torch.Tensor  # (..., H, W) bool: finite, non-negative intensities, S0 > eps, DoLP <= 1


# Masks cross the compiled regions as floats (1 / 0): inductor's bool stores are not vectorised and
# cost more than the whole Stokes solve (5.4 vs 1.5 ms for 940k pixels on 2 cores).


def _per_colour(I: torch.Tensor, P: torch.Tensor, eps: float, colour: bool):
    """Stokes, DoLP, AoLP per colour channel (elementwise in I's own layout), the grey Stokes and
    the input validity (float 1 / 0; all colours valid)."""
    ax = I.ndim - (4 if colour else 3)  # the angle axis
    S, ok = stokes_lsq(I, P, ax, True)
    rho, phi = dolp(S, ax, eps), aolp(S, ax)
    ok = ok.to(S.dtype)
    if not colour:
        return S, rho, phi, S.movedim(ax, 0).contiguous(), ok
    # colour mean and "all colours valid" as GEMVs over the contiguous trailing colour axis: a
    # reduction over a length-3 innermost axis compiles to a scalar stride-3 loop (4 ms vs 2.5 ms)
    C = S.shape[-1]
    mean_c = torch.full((C, 1), 1.0 / C, dtype=S.dtype, device=S.device)
    S_grey = (S.reshape(-1, C) @ mean_c).view(S.shape[:-1]).movedim(ax, 0)
    n_ok = (ok.reshape(-1, C) @ torch.ones_like(mean_c)).view(ok.shape[:-1])
    return S, rho, phi, S_grey, (n_ok > C - 0.5).to(S.dtype)


def _priors(S_grey: torch.Tensor, ok_in: torch.Tensor, eta: torch.Tensor, K, eps: float):
    """The priors of the grey Stokes and the combined validity (float 1 / 0)."""
    n_d, n_s1, n_s2, ok = priors_from_stokes(S_grey, eta, K, eps)
    return n_d, n_s1, n_s2, torch.where(ok, ok_in, 0.0)


# Two compiled regions, not one: fused into one loop, the colour mean's stride-3 reads would make
# the whole priors loop scalar; apart, both loops are contiguous and vectorised.
_compiled: dict[str, object] = {}


def _compiled_fn(name: str):
    if name not in _compiled:
        _compiled[name] = torch.compile({"colour": _per_colour, "priors": _priors}[name], dynamic=False)
    return _compiled[name]


def frame_features(
    I: ArrayLike,
    angles_deg: Sequence[float],
    eta: ArrayLike,
    K: ArrayLike | None = None,
    *,
    colour: bool = True,
    eps: float = 1e-8,
    compile: bool = False,
) -> FrameFeatures:
    """Stokes, DoLP, AoLP and the normal priors (n_d, n_s1, n_s2) of one polarisation frame.

    Args:
        I: the N polariser images, (..., N, H, W, C) with ``colour`` (as ``demosaic`` returns
            them: (4, H, W, 3)) or (..., N, H, W) without.
        angles_deg: polariser angles of the N images (>= 3 distinct mod 180).
        eta: real refractive index (> 1) for the priors: scalar or broadcastable against (..., H, W).
        K: intrinsics (3, 3) of the image for per-pixel ray frames; None for orthographic rays.
        colour: whether ``I`` has a trailing colour axis; priors then use the colour-mean Stokes.
        eps: S0 <= eps is treated as no signal (DoLP 0, invalid).
        compile: run the fused ``torch.compile`` kernel (see the module docstring).

    Returns:
        FrameFeatures(stokes, dolp, aolp, n_d, n_s1, n_s2, valid), numpy if I was numpy.

    Shape:
        I (..., N, H, W[, C]) -> stokes (..., 3, H, W[, C]), dolp / aolp (..., H, W[, C]),
        normals (..., H, W, 3), valid (..., H, W).
    """
    P_np = lsq_matrix(angles_deg)  # checks the angles
    as_np = not is_torch(I, eta, K)
    It, e = to_torch(I, eta)
    check_eta(e)
    n_img = 4 if colour else 3
    if It.ndim < n_img or It.shape[-n_img] != P_np.shape[1]:
        want = "(..., N, H, W, C)" if colour else "(..., N, H, W)"
        raise ValueError(f"I: expected {want} with N = {P_np.shape[1]} angles, got shape {tuple(It.shape)}")
    Kt = None
    if K is not None:
        (Kt,) = to_torch(K)
        Kt = Kt.to(It.dtype)
        if Kt.shape[-2:] != (3, 3):
            raise ValueError(f"K: expected (..., 3, 3), got shape {tuple(Kt.shape)}")
    P = torch.tensor(P_np, dtype=It.dtype, device=It.device)  # a copy: the cached array is read-only
    per_colour = _compiled_fn("colour") if compile else _per_colour
    priors = _compiled_fn("priors") if compile else _priors
    S, rho, phi, S_grey, ok_in = per_colour(It, P, float(eps), colour)
    n_d, n_s1, n_s2, ok = priors(S_grey, ok_in, e.to(It.dtype), Kt, float(eps))
    return from_torch(FrameFeatures(S, rho, phi, n_d, n_s1, n_s2, ok > 0), as_np)
