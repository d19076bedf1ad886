"""EXR (float images by named channel) and PNG (8/16-bit) reading and writing.

Every writer writes a temporary file in the target's folder and renames it into place, so a reader
never sees a half-written file. Readers raise ``ExrError`` / ``PngError`` (both ValueError) naming
the file (and the channel) for missing, truncated or corrupt files.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import io
import os
import sys
import tempfile
import threading
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path

import cv2
import numpy as np
import OpenEXR

from polar6d.errors import Polar6dError

__all__ = [
    "ExrError",
    "PngError",
    "STOKES_CHANNELS",
    "VECTOR_CHANNELS",
    "write_exr",
    "read_exr",
    "write_stokes_exr",
    "read_stokes_exr",
    "write_vector_exr",
    "read_vector_exr",
    "write_png",
    "read_png",
]

STOKES_CHANNELS: tuple[str, ...] = tuple(f"S{k}.{c}" for k in range(4) for c in "RGB")
VECTOR_CHANNELS: tuple[str, ...] = ("X", "Y", "Z")


class ExrError(Polar6dError):
    """An EXR file is missing, truncated, corrupt, or lacks a requested channel."""


class PngError(Polar6dError):
    """A PNG file is missing, truncated or not a decodable image."""


class _Captured:
    text = ""


_NATIVE_LOCK = threading.Lock()


@contextlib.contextmanager
def _native_output_captured() -> Iterator[_Captured]:
    """Capture what OpenEXR prints while the block runs: ``.text`` after it.

    OpenEXR's C code prints its diagnostics straight to file descriptor 2 and its Python binding
    prints a warning through ``sys.stdout``, so a corrupt file would put several library lines
    around polar6d's own one-line error. Both routes go to a capture here: fds 1 and 2 point at an
    anonymous file and ``sys.stdout`` / ``sys.stderr`` at a buffer. The lock keeps two threads from
    swapping the descriptors under each other. Where the descriptors cannot be duplicated (closed
    stdio), only the Python streams are captured.
    """
    out = _Captured()
    py_text = io.StringIO()
    with _NATIVE_LOCK, contextlib.ExitStack() as stack:
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        stack.enter_context(contextlib.redirect_stdout(py_text))
        stack.enter_context(contextlib.redirect_stderr(py_text))
        try:
            saved = (os.dup(1), os.dup(2))
        except OSError:
            saved = None
        buf = tempfile.TemporaryFile() if saved else None  # unlinked at once: nothing left in $TMPDIR
        try:
            if buf is not None:
                os.dup2(buf.fileno(), 1)
                os.dup2(buf.fileno(), 2)
            yield out
        finally:
            native = ""
            if buf is not None:
                _flush_c_stdio()  # C stdio buffers must drain into the capture, not into the real fd later
                os.dup2(saved[0], 1)
                os.dup2(saved[1], 2)
                buf.seek(0)
                native = buf.read().decode(errors="replace")
                buf.close()
            if saved:
                os.close(saved[0])
                os.close(saved[1])
            out.text = native + py_text.getvalue()


@functools.cache
def _libc():
    try:
        return ctypes.CDLL(None)
    except OSError:  # no C library handle for the process (not Linux / macOS)
        return None


def _flush_c_stdio() -> None:
    libc = _libc()
    if libc is not None:
        libc.fflush(None)


def atomic_write(path: str | os.PathLike, write: Callable[[str], None], suffix: str | None = None) -> None:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it to ``path`` (atomic).

    The temporary keeps ``suffix`` (default: the path's) because OpenCV and OpenEXR pick the format
    from the file name. On any failure the temporary is removed and ``path`` is left untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.name}.", suffix=path.suffix if suffix is None else suffix, dir=path.parent
    )
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; a dataset file should be readable like any other
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_exr(path: str | os.PathLike, channels: Mapping[str, np.ndarray], half: bool = False) -> None:
    """Write named single-channel float images to a ZIP-compressed scanline EXR.

    Args:
        channels: channel name -> 2-D array; all the same shape, finite.
        half: store float16 instead of float32.

    Shape:
        each channel (H, W).
    """
    if not isinstance(channels, Mapping) or not channels:
        raise ValueError(f"channels: need a non-empty dict of name -> (H, W) array for {path}")
    dtype = np.float16 if half else np.float32
    data, shape = {}, None
    for name, a in channels.items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"channels: channel names must be non-empty strings, got {name!r}")
        a = np.asarray(a)
        if a.ndim != 2 or a.size == 0:
            raise ValueError(f"channels[{name!r}]: expected a non-empty 2-D array, got shape {a.shape}")
        if shape is None:
            shape = a.shape
        elif a.shape != shape:
            raise ValueError(f"channels[{name!r}]: shape {a.shape} differs from the others' {shape}")
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            raise ValueError(f"channels[{name!r}]: dtype {a.dtype} is not numeric")
        if not np.isfinite(a).all():
            raise ValueError(f"channels[{name!r}]: contains NaN or infinite values")
        if half and np.abs(a).max() > np.finfo(np.float16).max:
            raise ValueError(f"channels[{name!r}]: values exceed the float16 range")
        data[name] = np.ascontiguousarray(a, dtype=dtype)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}

    def write(tmp: str) -> None:
        with OpenEXR.File(header, data) as f:
            f.write(tmp)

    atomic_write(path, write)


def read_exr(path: str | os.PathLike, channels: Iterable[str] | None = None) -> dict[str, np.ndarray]:
    """Read channels of an EXR as float32.

    Args:
        channels: names to read (all of them if None); a missing one raises ``ExrError``.

    Shape:
        each channel (H, W).
    """
    path = Path(path)
    if not path.is_file():
        raise ExrError(f"{path}: no such EXR file")
    with _native_output_captured() as native:
        try:
            with OpenEXR.File(str(path), separate_channels=True) as f:
                found = {name: c.pixels for name, c in f.channels().items()}
            failure = None
        except (RuntimeError, ValueError, OSError, TypeError) as e:
            failure = e
    if failure is not None:
        # OpenEXR's own lines ("FILE: (EXR_ERR_...) why") say more than the Python exception
        prefix = f"{path}: "
        ours = [ln[len(prefix) :] for ln in native.text.splitlines() if ln.startswith(prefix)]
        why = ours[-1] if ours else str(failure)
        raise ExrError(f"{path}: not a readable EXR (truncated or corrupt?): {why}") from failure
    if native.text:
        sys.stderr.write(native.text)  # a successful read's warnings are the user's to see
    if not found:
        raise ExrError(f"{path}: EXR has no channels")
    wanted = list(found) if channels is None else list(channels)
    out = {}
    for name in wanted:
        if name not in found:
            raise ExrError(f"{path}: missing channel {name!r} (has {sorted(found)})")
        a = np.asarray(found[name])
        if a.ndim != 2 or not np.issubdtype(a.dtype, np.floating):
            raise ExrError(
                f"{path}: channel {name!r} is not a float image (dtype {a.dtype}, shape {a.shape})"
            )
        out[name] = a.astype(np.float32, copy=False)
    return out


def write_stokes_exr(path: str | os.PathLike, S: np.ndarray, half: bool = False) -> None:
    """Write linear RGB Stokes images with channels S0.R S0.G S0.B S1.R ... S2.B [S3.*].

    Shape:
        S (3 or 4, H, W, 3).
    """
    S = np.asarray(S)
    if S.ndim != 4 or S.shape[0] not in (3, 4) or S.shape[3] != 3:
        raise ValueError(f"S: expected shape (3 or 4, H, W, 3) for {path}, got {S.shape}")
    if not np.isfinite(S).all():
        raise ValueError(f"S: contains NaN or infinite values (writing {path})")
    names = STOKES_CHANNELS[: 3 * S.shape[0]]
    write_exr(path, {n: S[i // 3, ..., i % 3] for i, n in enumerate(names)}, half=half)


def read_stokes_exr(path: str | os.PathLike) -> np.ndarray:
    """Read Stokes images written by ``write_stokes_exr`` (S3 if all three S3 channels exist).

    Shape:
        (3 or 4, H, W, 3) float32.
    """
    ch = read_exr(path)
    n_vec = 4 if any(n.startswith("S3.") for n in ch) else 3
    names = STOKES_CHANNELS[: 3 * n_vec]
    for n in names:
        if n not in ch:
            raise ExrError(f"{path}: missing channel {n!r} (has {sorted(ch)})")
    return np.stack([np.stack([ch[f"S{k}.{c}"] for c in "RGB"], axis=-1) for k in range(n_vec)])


def write_vector_exr(path: str | os.PathLike, v: np.ndarray, half: bool = False) -> None:
    """Write a 3-vector image (normals, NOCS) with channels X Y Z.

    Shape:
        v (H, W, 3).
    """
    v = np.asarray(v)
    if v.ndim != 3 or v.shape[2] != 3:
        raise ValueError(f"v: expected shape (H, W, 3) for {path}, got {v.shape}")
    write_exr(path, {n: v[..., i] for i, n in enumerate(VECTOR_CHANNELS)}, half=half)


def read_vector_exr(path: str | os.PathLike) -> np.ndarray:
    """Read a 3-vector image with channels X Y Z.

    Shape:
        (H, W, 3) float32.
    """
    ch = read_exr(path, VECTOR_CHANNELS)
    return np.stack([ch[n] for n in VECTOR_CHANNELS], axis=-1)


def write_png(path: str | os.PathLike, img: np.ndarray) -> None:
    """Write an 8- or 16-bit gray, RGB or RGBA PNG (RGB channel order in, as everywhere in polar6d).

    Shape:
        img (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), uint8 or uint16.
    """
    img = np.asarray(img)
    if img.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"img: PNG needs uint8 or uint16, got {img.dtype} (writing {path})")
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] in (1, 3, 4))) or img.size == 0:
        raise ValueError(f"img: expected (H, W), (H, W, 1|3|4), got shape {img.shape} (writing {path})")
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img))
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            f.write(buf.tobytes())

    atomic_write(path, write)


def read_png(path: str | os.PathLike) -> np.ndarray:
    """Read a PNG with its bit depth unchanged (RGB order for colour images).

    Shape:
        (H, W) gray, (H, W, 3) RGB or (H, W, 4) RGBA; uint8 or uint16.
    """
    path = Path(path)
    if not path.is_file():
        raise PngError(f"{path}: no such PNG file")
    data = np.frombuffer(path.read_bytes(), np.uint8)
    if data.size < 8 or data[:8].tobytes() != b"\x89PNG\r\n\x1a\n":
        raise PngError(f"{path}: not a PNG file")
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise PngError(f"{path}: PNG is truncated or corrupt")
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    return img
