"""eval.results: BOP CSV and ROI npz round trips, malformed input, ROI resampling convention."""

from __future__ import annotations

import numpy as np
import pytest

from eval.results import (
    BOP_HEADER,
    PoseEstimate,
    ResultsError,
    check_roi_alignment,
    read_bop_results,
    read_roi_npz,
    resample_nearest,
    roi_npz_path,
    roi_sample_grid,
    write_bop_results,
    write_roi_npz,
)


def _estimates(rng, n=5):
    out = []
    for k in range(n):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        q *= np.sign(np.linalg.det(q))  # a rotation, not a reflection (the reader refuses those)
        out.append(
            PoseEstimate(k % 2, 10 + k, 1 + k % 3, float(rng.uniform()), q, rng.normal(size=3) * 300, 0.25)
        )
    return out


def test_csv_round_trip_is_bit_exact(tmp_path):
    rng = np.random.default_rng(0)
    ests = _estimates(rng)
    path = tmp_path / "res.csv"
    write_bop_results(path, ests)
    assert path.read_text().splitlines()[0] == BOP_HEADER
    back = read_bop_results(path)
    assert len(back) == len(ests)
    for a, b in zip(ests, back):
        assert (a.scene_id, a.im_id, a.obj_id, a.score, a.time) == (
            b.scene_id,
            b.im_id,
            b.obj_id,
            b.score,
            b.time,
        )
        assert np.array_equal(a.R, b.R) and np.array_equal(a.t_mm, b.t_mm)
    assert [b.line for b in back] == list(range(2, 2 + len(ests)))


def test_csv_as_bop_toolkit_writes_it(tmp_path):
    # bop_toolkit: no trailing newline, python str() floats, time -1; header optional
    text = BOP_HEADER + "\n1,2,3,0.5,1.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0 1.0,10.0 -20.5 300.0,-1"
    (tmp_path / "a.csv").write_text(text)
    (tmp_path / "b.csv").write_text(text.split("\n", 1)[1] + "\n\n")
    for name in ("a.csv", "b.csv"):
        (e,) = read_bop_results(tmp_path / name)
        assert (e.scene_id, e.im_id, e.obj_id, e.score, e.time) == (1, 2, 3, 0.5, -1.0)
        np.testing.assert_array_equal(e.R, np.eye(3))
        np.testing.assert_array_equal(e.t_mm, [10.0, -20.5, 300.0])


@pytest.mark.parametrize(
    "bad, what",
    [
        ("1,2,3,0.5,1 0 0 0 1 0 0 0 1,0 0 0", "7 comma-separated"),
        ("1,2,3,0.5,1 0 0 0 1 0 0 0,0 0 0,-1", "R must have 9"),
        ("1,2,3,0.5,1 0 0 0 1 0 0 0 1,0 0,-1", "t must have 3"),
        ("1,x,3,0.5,1 0 0 0 1 0 0 0 1,0 0 0,-1", "im_id must be an integer"),
        ("1,2,3,nan,1 0 0 0 1 0 0 0 1,0 0 0,-1", "score is NaN"),
        ("1,2,3,0.5,1 0 0 0 1 0 0 0 a,0 0 0,-1", "R has a non-numeric"),
    ],
)
def test_csv_malformed_line_names_file_and_line(tmp_path, bad, what):
    good = "0,1,1,0.9,1 0 0 0 1 0 0 0 1,0 0 500,-1"
    path = tmp_path / "res.csv"
    path.write_text("\n".join([BOP_HEADER, good, good, bad, good]) + "\n")
    with pytest.raises(ResultsError, match=rf"res\.csv:4: .*{what}"):
        read_bop_results(path)


def _csv_with_R(tmp_path, R) -> object:
    path = tmp_path / "res.csv"
    good = "0,1,1,0.9,1 0 0 0 1 0 0 0 1,0 0 500,-1"
    bad = f"0,2,1,0.9,{' '.join(repr(float(x)) for x in np.asarray(R).reshape(9))},0 0 500,-1"
    path.write_text("\n".join([BOP_HEADER, good, bad]) + "\n")
    return path


def test_csv_rotation_tolerance(tmp_path):
    rng = np.random.default_rng(1)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    (_, e) = read_bop_results(_csv_with_R(tmp_path, np.round(q, 4)))  # rounded CSVs still pass
    np.testing.assert_allclose(e.R, q, atol=1e-4)
    with pytest.raises(ResultsError, match=r"res\.csv:3: R is not a rotation \(det -1\)$"):
        read_bop_results(_csv_with_R(tmp_path, q @ np.diag([1.0, 1.0, -1.0])))
    with pytest.raises(
        ResultsError, match=r"res\.csv:3: R is not a rotation \(det 3\.375, max\|R\^T R - I\| 1\.25\)"
    ):
        read_bop_results(_csv_with_R(tmp_path, 1.5 * q))
    with pytest.raises(
        ResultsError, match=r"res\.csv:3: R is not a rotation"
    ):  # 2e-3 off: beyond the tolerance
        read_bop_results(_csv_with_R(tmp_path, q @ np.diag([1.0, 1.0, 1.002])))


def test_csv_empty_file_is_refused_header_only_is_not(tmp_path):
    path = tmp_path / "res.csv"
    path.write_text("")
    with pytest.raises(ResultsError, match=r"res\.csv: empty file"):
        read_bop_results(path)
    path.write_text(BOP_HEADER + "\n")
    assert read_bop_results(path) == []


def test_csv_nan_pose_is_accepted_and_missing_file_named(tmp_path):
    path = tmp_path / "res.csv"
    path.write_text("0,1,1,0.9,nan nan nan nan nan nan nan nan nan,0 0 nan,-1\n")
    (e,) = read_bop_results(path)
    assert np.all(np.isnan(e.R))
    with pytest.raises(ResultsError, match="nope.csv: results file not found"):
        read_bop_results(tmp_path / "nope.csv")


def _roi_arrays(rng, M=3):
    n = rng.normal(size=(M, 64, 64, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return dict(
        scene_id=np.arange(M),
        im_id=np.arange(M) + 5,
        obj_id=np.ones(M, int),
        roi_xyxy=np.tile([10.0, 20.0, 74.0, 84.0], (M, 1)),
        normals=n,
        mask=rng.uniform(size=(M, 64, 64)),
    )


def test_roi_npz_round_trip_and_path(tmp_path):
    rng = np.random.default_rng(1)
    arr = _roi_arrays(rng)
    path = roi_npz_path(tmp_path / "run" / "preds.csv")
    assert path == tmp_path / "run" / "preds_roi.npz"
    write_roi_npz(path, **arr)
    roi = read_roi_npz(path)
    assert len(roi) == 3
    assert (
        roi.normals.dtype == np.float16 and roi.mask.dtype == np.float16 and roi.roi_xyxy.dtype == np.float32
    )
    np.testing.assert_array_equal(roi.normals, arr["normals"].astype(np.float16))
    np.testing.assert_array_equal(roi.im_id, arr["im_id"])
    assert [p.name for p in path.parent.iterdir()] == ["preds_roi.npz"]  # no temporary left


def test_roi_npz_errors(tmp_path):
    rng = np.random.default_rng(2)
    arr = _roi_arrays(rng)
    bad = dict(arr, normals=arr["normals"][:, :32])
    with pytest.raises(ResultsError, match=r"'normals' must have shape \(3, 64, 64, 3\)"):
        write_roi_npz(tmp_path / "x_roi.npz", **bad)
    assert not (tmp_path / "x_roi.npz").exists()
    with pytest.raises(ResultsError, match="'roi_xyxy' row 1"):
        write_roi_npz(
            tmp_path / "x_roi.npz",
            **dict(arr, roi_xyxy=np.array([[0, 0, 1, 1], [5, 0, 5, 1], [0, 0, 1, 1.0]])),
        )
    np.savez(tmp_path / "miss_roi.npz", scene_id=arr["scene_id"])
    with pytest.raises(ResultsError, match=r"miss_roi\.npz: missing arrays"):
        read_roi_npz(tmp_path / "miss_roi.npz")
    (tmp_path / "corrupt_roi.npz").write_bytes(b"PK\x03\x04garbage")
    with pytest.raises(ResultsError, match=r"corrupt_roi\.npz: not an \.npz file"):
        read_roi_npz(tmp_path / "corrupt_roi.npz")
    # random bytes: np.load would call them a pickle and suggest allow_pickle=True; not repeated here
    (tmp_path / "random_roi.npz").write_bytes(rng.bytes(300))
    with pytest.raises(ResultsError, match=r"random_roi\.npz: not an \.npz file") as e:
        read_roi_npz(tmp_path / "random_roi.npz")
    assert "allow_pickle" not in str(e.value)


def test_roi_alignment_check(tmp_path):
    rng = np.random.default_rng(3)
    arr = _roi_arrays(rng, M=2)
    write_roi_npz(tmp_path / "r_roi.npz", **arr)
    roi = read_roi_npz(tmp_path / "r_roi.npz")
    ests = [
        PoseEstimate(0, 5, 1, 1.0, np.eye(3), np.zeros(3), line=2),
        PoseEstimate(1, 6, 1, 1.0, np.eye(3), np.zeros(3), line=3),
    ]
    check_roi_alignment(roi, ests, "r_roi.npz", "r.csv")
    ests[1].obj_id = 7
    with pytest.raises(ResultsError, match=r"row 1 is \(scene 1, im 6, obj 1\) but r\.csv:3"):
        check_roi_alignment(roi, ests, "r_roi.npz", "r.csv")
    with pytest.raises(ResultsError, match="2 rows but r.csv has 1"):
        check_roi_alignment(roi, ests[:1], "r_roi.npz", "r.csv")


def test_roi_grid_pixel_centre_convention():
    # a box exactly covering pixels 0..63 (edges -1/2 .. 63 + 1/2) samples each pixel centre once
    xs, ys = roi_sample_grid([-0.5, -0.5, 63.5, 63.5])
    np.testing.assert_allclose(xs, np.arange(64))
    np.testing.assert_allclose(ys, np.arange(64))
    img = np.arange(100 * 120).reshape(100, 120)
    np.testing.assert_array_equal(resample_nearest(img, [9.5, 19.5, 73.5, 83.5]), img[20:84, 10:74])
    # a box covering 32 pixels: every source pixel is repeated twice; sample positions u0 - 1/4, u0 + 1/4
    xs, _ = roi_sample_grid([9.5, 0, 41.5, 1])
    np.testing.assert_allclose(xs[:4], [9.75, 10.25, 10.75, 11.25])
    out = resample_nearest(img, [9.5, 19.5, 41.5, 51.5])
    np.testing.assert_array_equal(out, np.repeat(np.repeat(img[20:52, 10:42], 2, axis=0), 2, axis=1))
    # samples outside the image are filled
    out = resample_nearest(img.astype(float), [-32.5, -0.5, 31.5, 63.5], fill=-1.0)
    assert np.all(out[:, :32] == -1.0) and np.array_equal(out[:, 32:], img[:64, :32])
    # channel dimensions are carried along
    vec = np.stack([img, -img, 2 * img], axis=-1)
    assert resample_nearest(vec, [9.5, 19.5, 73.5, 83.5]).shape == (64, 64, 3)
