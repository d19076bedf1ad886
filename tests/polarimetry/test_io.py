"""EXR / PNG I/O: round trips, named channels, corrupt and truncated files, atomic writes."""

import os

import numpy as np
import OpenEXR
import pytest

from polarimetry.io import (
    STOKES_CHANNELS,
    ExrError,
    PngError,
    read_exr,
    read_png,
    read_stokes_exr,
    read_vector_exr,
    write_exr,
    write_png,
    write_stokes_exr,
    write_vector_exr,
)


def _stokes(rng, n=3, H=12, W=10):
    S = rng.normal(0, 1, (n, H, W, 3)).astype(np.float32)
    S[0] = np.abs(S[0]) * 3 + 0.1
    return S


def test_exr_round_trip_float32_exact_and_channel_names(tmp_path):
    rng = np.random.default_rng(0)
    ch = {"depth": rng.random((7, 9)).astype(np.float32) * 1e3, "A.x": rng.normal(size=(7, 9))}
    p = tmp_path / "a.exr"
    write_exr(p, ch)
    with OpenEXR.File(str(p), separate_channels=True) as f:  # what another tool sees
        assert sorted(f.channels()) == ["A.x", "depth"]
        assert f.header()["compression"] == OpenEXR.ZIP_COMPRESSION
    out = read_exr(p)
    assert sorted(out) == ["A.x", "depth"]
    for k, v in ch.items():
        assert out[k].dtype == np.float32 and out[k].shape == (7, 9)
        np.testing.assert_array_equal(out[k], v.astype(np.float32))
    only = read_exr(p, ["depth"])
    assert list(only) == ["depth"]


def test_exr_half_tolerance(tmp_path):
    a = np.linspace(-100, 100, 60, dtype=np.float32).reshape(6, 10)
    write_exr(tmp_path / "h.exr", {"v": a}, half=True)
    with OpenEXR.File(str(tmp_path / "h.exr"), separate_channels=True) as f:
        assert f.channels()["v"].pixels.dtype == np.float16
    b = read_exr(tmp_path / "h.exr")["v"]
    assert b.dtype == np.float32
    np.testing.assert_allclose(b, a, rtol=2**-11, atol=0)  # float16: 11-bit significand
    assert not np.array_equal(b, a)  # really stored at half precision
    with pytest.raises(ValueError, match="float16"):
        write_exr(tmp_path / "big.exr", {"v": np.full((2, 2), 1e6)}, half=True)


@pytest.mark.parametrize("n", [3, 4])
def test_stokes_exr_round_trip(tmp_path, n):
    S = _stokes(np.random.default_rng(n), n)
    p = tmp_path / "pol.exr"
    write_stokes_exr(p, S)
    assert sorted(read_exr(p)) == sorted(STOKES_CHANNELS[: 3 * n])
    # channel S1.G is exactly S[1, ..., 1]
    np.testing.assert_array_equal(read_exr(p, ["S1.G"])["S1.G"], S[1, ..., 1])
    R = read_stokes_exr(p)
    assert R.shape == S.shape and R.dtype == np.float32
    np.testing.assert_array_equal(R, S)


def test_vector_exr_round_trip(tmp_path):
    v = np.random.default_rng(1).normal(size=(5, 6, 3)).astype(np.float32)
    write_vector_exr(tmp_path / "n.exr", v)
    assert sorted(read_exr(tmp_path / "n.exr")) == ["X", "Y", "Z"]
    np.testing.assert_array_equal(read_exr(tmp_path / "n.exr", ["Y"])["Y"], v[..., 1])
    np.testing.assert_array_equal(read_vector_exr(tmp_path / "n.exr"), v)


def test_exr_missing_channel_names_channel_and_file(tmp_path):
    p = tmp_path / "pol.exr"
    S = _stokes(np.random.default_rng(2))
    ch = {n: S[i // 3, ..., i % 3] for i, n in enumerate(STOKES_CHANNELS[:9]) if n != "S2.B"}
    write_exr(p, ch)
    with pytest.raises(ExrError, match=r"pol\.exr.*S2\.B"):
        read_stokes_exr(p)
    with pytest.raises(ExrError, match=r"pol\.exr.*'Q'"):
        read_exr(p, ["S0.R", "Q"])
    with pytest.raises(ExrError, match="X"):
        read_vector_exr(p)


@pytest.mark.parametrize("cut", [0.5, 0.97, 40 / 1e9])
def test_truncated_exr_raises_naming_file(tmp_path, cut, capfd):
    p = tmp_path / "full.exr"
    write_stokes_exr(p, _stokes(np.random.default_rng(3), H=64, W=64))
    data = p.read_bytes()
    bad = tmp_path / "truncated.exr"
    bad.write_bytes(data[: max(8, int(len(data) * cut))])
    with pytest.raises(ExrError, match=r"truncated\.exr"):
        read_stokes_exr(bad)
    # OpenEXR's own lines (C code on fd 2, its binding's warning on sys.stdout) stay in the capture
    assert capfd.readouterr() == ("", "")
    print("stdout after")  # and both routes work normally again afterwards
    os.write(2, b"fd 2 after\n")
    assert capfd.readouterr() == ("stdout after\n", "fd 2 after\n")


def test_garbage_and_missing_exr(tmp_path, capfd):
    bad = tmp_path / "garbage.exr"
    bad.write_bytes(np.random.default_rng(4).bytes(4096))
    with pytest.raises(ExrError, match=r"garbage\.exr"):
        read_exr(bad)
    # valid header, corrupted compressed pixel data (smooth data so chunks are really zlib streams,
    # whose checksum catches the damage; EXR itself has no checksum for chunks stored uncompressed)
    p = tmp_path / "corrupt.exr"
    write_exr(p, {"v": np.add.outer(np.arange(64.0), np.arange(64.0)).astype(np.float32)})
    data = bytearray(p.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 64] = np.random.default_rng(6).bytes(64)
    p.write_bytes(bytes(data))
    with pytest.raises(ExrError, match=r"corrupt\.exr.*decompress"):  # the library's reason, one line
        read_exr(p)
    with pytest.raises(ExrError, match=r"nope\.exr"):
        read_exr(tmp_path / "nope.exr")
    assert capfd.readouterr() == ("", "")


def test_exr_writer_rejects_bad_input_and_leaves_nothing(tmp_path):
    with pytest.raises(ValueError, match="S"):
        write_stokes_exr(tmp_path / "a.exr", np.zeros((2, 4, 4, 3)))
    S = _stokes(np.random.default_rng(0))
    S[0, 1, 1, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        write_stokes_exr(tmp_path / "a.exr", S)
    with pytest.raises(ValueError, match="'b'"):
        write_exr(tmp_path / "a.exr", {"a": np.zeros((3, 3)), "b": np.zeros((3, 4))})
    with pytest.raises(ValueError, match="v"):
        write_vector_exr(tmp_path / "a.exr", np.zeros((3, 3, 2)))
    assert os.listdir(tmp_path) == []


def test_exr_overwrite_is_atomic_rename(tmp_path):
    p = tmp_path / "sub" / "x.exr"  # parent folders are created
    write_exr(p, {"v": np.zeros((2, 2), np.float32)})
    ino = p.stat().st_ino
    write_exr(p, {"v": np.ones((2, 2), np.float32)})
    assert p.stat().st_ino != ino  # replaced by rename, not rewritten in place
    assert os.listdir(p.parent) == ["x.exr"]  # no temporaries left behind
    assert read_exr(p)["v"].sum() == 4
    assert (p.stat().st_mode & 0o777) == 0o644


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("shape", [(9, 13), (9, 13, 3), (9, 13, 4)])
def test_png_round_trip(tmp_path, dtype, shape):
    rng = np.random.default_rng(7)
    img = rng.integers(0, np.iinfo(dtype).max + 1, shape, dtype=dtype)
    p = tmp_path / "img.png"
    write_png(p, img)
    out = read_png(p)
    assert out.dtype == dtype and out.shape == shape
    np.testing.assert_array_equal(out, img)
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_png_rgb_order_on_disk(tmp_path):
    """Red stays red for other tools: decode with OpenCV directly (BGR) and compare."""
    import cv2

    img = np.zeros((4, 4, 3), np.uint8)
    img[..., 0] = 255  # pure red in RGB
    write_png(tmp_path / "r.png", img)
    bgr = cv2.imread(str(tmp_path / "r.png"), cv2.IMREAD_UNCHANGED)
    assert bgr[0, 0].tolist() == [0, 0, 255]
    assert read_png(tmp_path / "r.png")[0, 0].tolist() == [255, 0, 0]


def test_png_errors_name_file(tmp_path):
    p = tmp_path / "good.png"
    write_png(p, np.full((32, 32), 7, np.uint16))
    data = p.read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(PngError, match=r"cut\.png"):
        read_png(tmp_path / "cut.png")
    (tmp_path / "junk.png").write_bytes(np.random.default_rng(8).bytes(500))
    with pytest.raises(PngError, match=r"junk\.png"):
        read_png(tmp_path / "junk.png")
    with pytest.raises(PngError, match=r"missing\.png"):
        read_png(tmp_path / "missing.png")
    with pytest.raises(ValueError, match="uint8 or uint16"):
        write_png(tmp_path / "f.png", np.zeros((4, 4), np.float32))
    with pytest.raises(ValueError, match="img"):
        write_png(tmp_path / "f.png", np.zeros((4, 4, 2), np.uint8))
    assert sorted(os.listdir(tmp_path)) == ["cut.png", "good.png", "junk.png"]
