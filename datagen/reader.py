"""Read a polar6d dataset (synthetic or ingested captures): BOP annotations plus the polarimetric files.

Every accessor checks what it reads (shape against the frame's camera, dtype, finite values) and
raises an error naming the file: ``ExrError`` / ``PngError`` (ValueError) from ``polarimetry.io``
for unreadable images, ``FileNotFoundError`` for missing ones, ``DatasetError`` for files that
decode but do not fit the dataset. With ``verify=True`` every file read is also checked against the
sha256 in ``dataset.json``.
"""

from __future__ import annotations

import contextlib
import functools
from pathlib import Path

import numpy as np

from polar6d.errors import Polar6dError

from . import layout


class DatasetError(Polar6dError):
    """A dataset file exists and decodes but is inconsistent (wrong size, dtype, NaN, bad sha256)."""


@contextlib.contextmanager
def _structure_of(*paths: Path):
    """Turn the KeyError / TypeError of a JSON that parses but has the wrong layout (a list where a
    mapping belongs, a missing field) into a DatasetError naming the file."""
    try:
        yield
    except (KeyError, TypeError, AttributeError, ValueError, IndexError) as e:
        if isinstance(e, DatasetError) or any(str(p) in str(e) for p in paths):
            raise
        what = " or ".join(str(p) for p in paths)
        raise DatasetError(f"{what}: unexpected layout ({type(e).__name__}: {e})") from None


def config_sensor_camera(config_path: str | Path) -> dict | None:
    """The sensor camera (a ``CameraModel`` dict) that the scene config renders raw/ mosaics with, None
    without a ``sensor`` section: the camera of a dataset before it is rendered. A bad config raises
    ``ConfigError`` naming the key."""
    from .config import load_config

    return load_config(config_path).sensor_camera_dict()


class DatasetReader:
    """Random access to one dataset folder; cheap to pickle (DataLoader workers), caches the JSONs."""

    def __init__(self, root: str | Path, verify: bool = False):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: dataset folder not found")
        self.verify = verify
        manifest = self.root / layout.MANIFEST
        self.manifest: dict | None = layout.read_json(manifest) if manifest.is_file() else None
        self._sha: dict[str, str] | None = None
        if verify:
            if self.manifest is None:
                raise FileNotFoundError(f"{manifest}: verify=True needs the dataset manifest")
            self._sha = {}
            for fr in self.manifest.get("frames", []):
                self._sha.update(fr.get("files", {}))
            self._sha.update(self.manifest.get("files", {}))

    # ------------------------------------------------------------------------------------ dataset
    @functools.cache  # noqa: B019 - one reader per dataset, lives as long as the dataset is used
    def objects(self) -> dict[int, dict]:
        """models/objects.json: {obj_id: {"name", "material", "transparent", "prior_eta"}}."""
        self._check_sha(self.root / layout.OBJECTS)
        return layout.read_objects(self.root)

    @functools.cache  # noqa: B019
    def models_info(self) -> dict[int, dict]:
        """models/models_info.json: {obj_id: {diameter, min_x, size_x, ..., symmetries_*}} in mm."""
        self._check_sha(self.root / layout.MODELS_INFO)
        return layout.read_models_info(self.root)

    def model_points_mm(self, obj_id: int) -> np.ndarray:
        """All vertices of the model in mm. Shape: (V, 3) float64."""
        path = layout.model_path(self.root, obj_id)
        self._check_sha(path)
        try:
            return layout.read_model_points_mm(self.root, obj_id)
        except (ValueError, IndexError, KeyError, TypeError) as e:  # trimesh's errors do not name the file
            if str(path) in str(e):
                raise
            raise DatasetError(f"{path}: not a readable PLY model ({type(e).__name__}: {e})") from None

    def splits(self) -> list[str]:
        """Folders holding scene folders (``000000``, ...); models/, preview/ etc. are not splits."""
        return sorted(
            p.name
            for p in self.root.iterdir()
            if p.is_dir() and any(q.is_dir() and q.name.isdigit() for q in p.iterdir())
        )

    def scenes(self, split: str) -> list[int]:
        return layout.list_scenes(self.root, split)

    def frames(self, split: str) -> list[tuple[int, int]]:
        """All (scene_id, im_id) of a split, sorted (the frames listed in each scene_camera.json)."""
        return [(s, i) for s in self.scenes(split) for i in sorted(self._scene_camera(split, s))]

    def sensor_camera(self):
        """The polarisation camera model the ``raw/`` mosaics were made with (``CameraModel``), or None."""
        cam = (self.manifest or {}).get("sensor_camera")
        if cam is None:
            return None
        from polarimetry.sensor import CameraModel

        return CameraModel.from_dict(cam)

    # ------------------------------------------------------------------------------------ scenes
    @functools.lru_cache(maxsize=64)  # noqa: B019
    def _scene_camera(self, split: str, scene_id: int) -> dict[int, dict]:
        path = layout.scene_dir(self.root, split, scene_id) / "scene_camera.json"
        self._check_sha(path)
        with _structure_of(path):
            return layout.read_scene_camera(self.root, split, scene_id)

    @functools.lru_cache(maxsize=64)  # noqa: B019
    def _scene_gt(self, split: str, scene_id: int) -> tuple[dict, dict]:
        d = layout.scene_dir(self.root, split, scene_id)
        self._check_sha(d / "scene_gt.json")
        self._check_sha(d / "scene_gt_info.json")
        with _structure_of(d / "scene_gt.json"):
            gts = layout.read_scene_gt(self.root, split, scene_id)
        with _structure_of(d / "scene_gt_info.json"):
            infos = layout.read_scene_gt_info(self.root, split, scene_id)
        return gts, infos

    def camera(self, split: str, scene_id: int, im_id: int) -> dict:
        """dict(K (3, 3) float64, width, height, depth_scale) of one frame."""
        cams = self._scene_camera(split, scene_id)
        if im_id not in cams:
            path = layout.scene_dir(self.root, split, scene_id) / "scene_camera.json"
            raise KeyError(f"{path}: no entry for im_id {im_id}")
        c = cams[im_id]
        width, height = c.get("width"), c.get("height")
        if width is None or height is None:
            bop = layout.read_json(self.root / layout.CAMERA)
            width, height = bop["width"], bop["height"]
        return {
            "K": np.array(c["cam_K"], dtype=np.float64),
            "width": int(width),
            "height": int(height),
            "depth_scale": float(c.get("depth_scale", layout.DEFAULT_DEPTH_SCALE)),
        }

    def gt(self, split: str, scene_id: int, im_id: int) -> list[dict]:
        """Annotated instances of a frame: dict(gt_id, obj_id, T_cam_obj_mm (4, 4) float64, bbox_obj,
        bbox_visib (x, y, w, h), visib_fract, px_count_visib)."""
        gts, infos = self._scene_gt(split, scene_id)
        path = layout.scene_dir(self.root, split, scene_id)
        if im_id not in gts:
            raise KeyError(f"{path / 'scene_gt.json'}: no entry for im_id {im_id}")
        info = infos.get(im_id)
        if info is None or len(info) != len(gts[im_id]):
            raise DatasetError(
                f"{path / 'scene_gt_info.json'}: entries for im_id {im_id} do not match scene_gt"
            )
        out = []
        with _structure_of(path / "scene_gt.json", path / "scene_gt_info.json"):
            for gt_id, (g, i) in enumerate(zip(gts[im_id], info)):
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = g["cam_R_m2c"], g["cam_t_m2c"]
                out.append(
                    {
                        "gt_id": gt_id,
                        "obj_id": int(g["obj_id"]),
                        "T_cam_obj_mm": T,
                        "bbox_obj": list(i["bbox_obj"]),
                        "bbox_visib": list(i["bbox_visib"]),
                        "visib_fract": float(i["visib_fract"]),
                        "px_count_visib": int(i["px_count_visib"]),
                    }
                )
        return out

    # ------------------------------------------------------------------------------------ images
    def _frame_file(self, split: str, scene_id: int, kind: str, im_id: int) -> Path:
        return layout.frame_path(self.root, split, scene_id, kind, im_id)

    def _size(self, split, scene_id, im_id) -> tuple[int, int]:
        c = self.camera(split, scene_id, im_id)
        return c["height"], c["width"]

    def _check(self, path: Path, a: np.ndarray, shape: tuple, dtypes: tuple | None = None) -> np.ndarray:
        if a.shape != shape:
            raise DatasetError(f"{path}: shape {a.shape}, expected {shape} (the frame's camera)")
        if dtypes is not None and a.dtype not in dtypes:
            raise DatasetError(f"{path}: dtype {a.dtype}, expected {' or '.join(map(str, dtypes))}")
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise DatasetError(f"{path}: contains NaN or infinite values")
        return a

    def _check_sha(self, path: Path) -> None:
        if self._sha is None:
            return
        rel = path.relative_to(self.root).as_posix()
        digest = self._sha.get(rel)
        if digest is None:
            raise DatasetError(f"{path}: not listed in {self.root / layout.MANIFEST}")
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such file")
        if layout.sha256_file(path) != digest:
            raise DatasetError(f"{path}: sha256 differs from {layout.MANIFEST} (corrupt or modified)")

    def _png(self, path: Path, shape: tuple, dtypes: tuple) -> np.ndarray:
        from polarimetry.io import read_png

        self._check_sha(path)
        return self._check(path, read_png(path), shape, dtypes)

    def _exr_vec(self, path: Path, shape: tuple) -> np.ndarray:
        from polarimetry.io import read_vector_exr

        self._check_sha(path)
        return self._check(path, read_vector_exr(path), shape)

    def stokes(self, split: str, scene_id: int, im_id: int) -> np.ndarray:
        """Linear Stokes before the sensor model. Shape: (3 | 4, H, W, 3) float32."""
        from polarimetry.io import read_stokes_exr

        H, W = self._size(split, scene_id, im_id)
        p = self._frame_file(split, scene_id, "pol", im_id)
        self._check_sha(p)
        S = read_stokes_exr(p)
        return self._check(p, S, (S.shape[0], H, W, 3))

    def rgb(self, split: str, scene_id: int, im_id: int) -> np.ndarray:
        """The tone-mapped S0 (BOP rgb/). Shape: (H, W, 3) uint8."""
        H, W = self._size(split, scene_id, im_id)
        return self._png(self._frame_file(split, scene_id, "rgb", im_id), (H, W, 3), (np.uint8,))

    def raw(self, split: str, scene_id: int, im_id: int) -> np.ndarray | None:
        """The sensor mosaic, or None when the dataset has no raw/. Shape: (H, W) uint16."""
        p = self._frame_file(split, scene_id, "raw", im_id)
        if not p.is_file():
            return None
        return self._png(p, self._size(split, scene_id, im_id), (np.uint16,))

    def depth_mm(self, split: str, scene_id: int, im_id: int) -> np.ndarray:
        """z-depth in mm, 0 = no measurement. Shape: (H, W) float32."""
        c = self.camera(split, scene_id, im_id)
        p = self._frame_file(split, scene_id, "depth", im_id)
        d = self._png(p, (c["height"], c["width"]), (np.uint16,))
        return (d.astype(np.float64) * c["depth_scale"]).astype(np.float32)

    def normals(self, split: str, scene_id: int, im_id: int) -> np.ndarray:
        """Camera-frame shading normals facing the camera, 0 off-object. Shape: (H, W, 3) float32."""
        H, W = self._size(split, scene_id, im_id)
        return self._exr_vec(self._frame_file(split, scene_id, "normal", im_id), (H, W, 3))

    def nocs(self, split: str, scene_id: int, im_id: int) -> np.ndarray:
        """Object coordinates in [0, 1] by the model box (models_info), 0 off-object. Shape: (H, W, 3)."""
        H, W = self._size(split, scene_id, im_id)
        return self._exr_vec(self._frame_file(split, scene_id, "nocs", im_id), (H, W, 3))

    def _mask(self, kind: str, split: str, scene_id: int, im_id: int, gt_id: int) -> np.ndarray:
        p = layout.instance_path(self.root, split, scene_id, kind, im_id, gt_id)
        m = self._png(p, self._size(split, scene_id, im_id), (np.uint8,))
        bad = (m != 0) & (m != 255)
        if bad.any():
            raise DatasetError(f"{p}: mask values other than 0 / 255 ({int(bad.sum())} px)")
        return m == 255

    def mask_visib(self, split: str, scene_id: int, im_id: int, gt_id: int) -> np.ndarray:
        """Visible part of instance gt_id. Shape: (H, W) bool."""
        return self._mask("mask_visib", split, scene_id, im_id, gt_id)

    def mask(self, split: str, scene_id: int, im_id: int, gt_id: int) -> np.ndarray:
        """Full (amodal, in-image) silhouette of instance gt_id. Shape: (H, W) bool."""
        return self._mask("mask", split, scene_id, im_id, gt_id)
