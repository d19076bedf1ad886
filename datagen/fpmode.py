"""The calling thread's floating-point mode: subnormals flushed to zero, as in Dr.Jit's worker threads.

Dr.Jit's LLVM backend runs kernels on its own thread pool, whose threads flush subnormal results to
zero and treat subnormal inputs as zero (FTZ/DAZ); with one thread (``dr.set_thread_count(1)``) it runs
them on the calling thread, whose mode is the C default (subnormals kept). The same frame therefore
rendered with 1 or 2 threads differed in the last bits of values near 1e-38 (Stokes S3 of a glossy
pixel). Rendering inside ``flush_subnormals()`` gives every thread the same mode, so the bytes written
do not depend on the thread or worker count.

x86-64 (MXCSR FTZ | DAZ) and aarch64 (FPCR.FZ) through glibc's fegetenv/fesetenv; elsewhere a no-op.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform
from contextlib import contextmanager

__all__ = ["flush_subnormals", "subnormals_flushed"]

_MACHINE = platform.machine().lower()
# glibc's fenv_t: x86-64 = x87 environment (28 bytes) + mxcsr (uint32); aarch64 = fpcr, fpsr (uint32 each)
_ENV_SIZE, _WORD, _BITS = {
    "x86_64": (32, 7, (1 << 15) | (1 << 6)),  # MXCSR FTZ (bit 15) | DAZ (bit 6)
    "amd64": (32, 7, (1 << 15) | (1 << 6)),
    "aarch64": (8, 0, 1 << 24),  # FPCR.FZ
    "arm64": (8, 0, 1 << 24),
}.get(_MACHINE, (0, 0, 0))


def _libm():
    name = ctypes.util.find_library("m")
    return ctypes.CDLL(name) if name and _ENV_SIZE else None


_LIBM = _libm()


def _env():
    env = (ctypes.c_uint32 * (_ENV_SIZE // 4))()
    if _LIBM.fegetenv(ctypes.byref(env)) != 0:
        raise OSError("fegetenv failed")
    return env


def subnormals_flushed() -> bool | None:
    """Whether this thread flushes subnormals (None where the mode cannot be read here)."""
    if _LIBM is None:
        return None
    return bool(_env()[_WORD] & _BITS == _BITS)


@contextmanager
def flush_subnormals():
    """Flush subnormals to zero in this thread for the duration of the block; the old mode is restored."""
    if _LIBM is None:
        yield
        return
    old = _env()
    new = _env()
    new[_WORD] |= _BITS
    _LIBM.fesetenv(ctypes.byref(new))
    try:
        yield
    finally:
        _LIBM.fesetenv(ctypes.byref(old))
