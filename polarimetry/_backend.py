"""numpy / torch dispatch: every formula is written once, in torch.

numpy arrays in -> numpy arrays out (computed through zero-copy torch views), torch tensors in ->
torch tensors out with autograd intact. Integer inputs are promoted to float64 (numpy) or the
default float dtype (torch).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

ArrayLike = Any  # np.ndarray | torch.Tensor | float


def is_torch(*xs: ArrayLike) -> bool:
    return any(isinstance(x, torch.Tensor) for x in xs)


def _float_dtype(xs: tuple) -> torch.dtype:
    for x in xs:
        if isinstance(x, torch.Tensor) and x.is_floating_point():
            return x.dtype
    for x in xs:
        if isinstance(x, np.ndarray) and np.issubdtype(x.dtype, np.floating) and x.dtype != np.float16:
            return torch.float64 if x.dtype == np.float64 else torch.float32
    return torch.float64 if not is_torch(*xs) else torch.get_default_dtype()


def _device(xs: tuple) -> torch.device:
    for x in xs:
        if isinstance(x, torch.Tensor):
            return x.device
    return torch.device("cpu")


def to_torch(*xs: ArrayLike) -> tuple[torch.Tensor, ...]:
    """Convert all inputs to tensors of one floating dtype and device (the first float input's)."""
    dtype, device = _float_dtype(xs), _device(xs)
    out = []
    for x in xs:
        if isinstance(x, torch.Tensor):
            out.append(x.to(dtype=dtype, device=device))
        else:
            a = np.asarray(x)
            if not a.flags.writeable:
                a = a.copy()
            out.append(torch.as_tensor(a, device=device).to(dtype))
    return tuple(out)


def from_torch(t: Any, as_numpy: bool) -> Any:
    """Convert a result (tensor, tuple or NamedTuple of tensors) back to numpy when asked."""
    if not as_numpy:
        return t
    if isinstance(t, torch.Tensor):
        return t.detach().cpu().numpy()
    if isinstance(t, tuple):
        vals = [from_torch(v, True) for v in t]
        return type(t)(*vals) if hasattr(t, "_fields") else tuple(vals)
    return t


def _needs_grad(*xs: torch.Tensor) -> bool:
    return torch.is_grad_enabled() and any(x.requires_grad for x in xs)


def safe_sqrt(x: torch.Tensor) -> torch.Tensor:
    """sqrt with a zero (not infinite) gradient at 0 and 0 for negative inputs."""
    if not _needs_grad(x):  # same values, two passes instead of four
        return torch.sqrt(torch.clamp_min(x, 0.0))
    pos = x > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, x, torch.ones_like(x))), torch.zeros_like(x))


_TAN_15 = 2.0 - math.sqrt(3.0)  # tan(pi/12)
_SQRT3 = math.sqrt(3.0)


def atan2_series(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """atan2 from + - * / and selects only, for torch.compile: one fused loop instead of a libm call.

    Octant reduction to t = min/max in [0, 1], then t > tan(15 deg) -> (sqrt3 t - 1) / (t + sqrt3)
    (+ 30 deg), so |u| <= tan(15 deg) and the Taylor series to u^9 is exact to u^11 / 11 < 5e-8 rad.
    Equals torch.atan2 to ~2e-7 rad (float32 rounding) for finite input, 0 at the origin; NaN when
    both inputs are infinite (torch.atan2 gives +-45 / 135 deg there).
    """
    ax, ay = x.abs(), y.abs()
    swap = ay > ax  # selects, not maximum/minimum: their gradient splits at ties
    mx, mn = torch.where(swap, ay, ax), torch.where(swap, ax, ay)
    t = mn / torch.where(mx > 0, mx, torch.ones_like(mx))  # [0, 1]
    big = t > _TAN_15
    u = torch.where(big, (_SQRT3 * t - 1.0) / (t + _SQRT3), t)
    u2 = u * u
    a = u * (1.0 + u2 * (-1.0 / 3 + u2 * (1.0 / 5 + u2 * (-1.0 / 7 + u2 * (1.0 / 9)))))
    a = torch.where(big, a + math.pi / 6, a)
    a = torch.where(swap, 0.5 * math.pi - a, a)
    a = torch.where(x < 0, math.pi - a, a)
    return torch.where(y < 0, -a, a)


def mod_pi(angle: torch.Tensor) -> torch.Tensor:
    """``angle`` modulo pi, in [0, pi): ``torch.remainder`` alone can return pi itself (-tiny + pi
    rounds to pi), which an AoLP in [0, pi) must not be."""
    a = torch.remainder(angle, math.pi)
    return torch.where(a < math.pi, a, a - math.pi)


def safe_atan2(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """atan2 whose gradient is 0 (not NaN) at the origin, where the angle is undefined.

    Under torch.compile it is ``atan2_series`` (the vectorised libm atan2 was a quarter of the
    fused frame kernel's time); eagerly torch.atan2.
    """
    if torch.compiler.is_compiling():
        return atan2_series(y, x)  # 0 at the origin, and its gradient there is finite
    if not _needs_grad(x, y):  # torch.atan2(0, 0) is already 0
        return torch.atan2(y, x)
    nz = (x * x + y * y) > 0
    one = torch.ones_like(x)
    return torch.where(
        nz, torch.atan2(torch.where(nz, y, 0 * y), torch.where(nz, x, one)), torch.zeros_like(x)
    )


def check_eta(eta: torch.Tensor, name: str = "eta") -> None:
    if not bool(torch.isfinite(eta).all()):
        raise ValueError(f"{name} must be finite")
    if bool((eta <= 1).any()):
        raise ValueError(
            f"{name} must be > 1 (a refractive index relative to air); got min {float(eta.min()):g}"
        )
