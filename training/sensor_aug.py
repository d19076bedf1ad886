"""A target camera's sensor simulated on clean synthetic Stokes frames.

Synthetic training frames hold the clean Stokes of the render; a capture arrives as a raw mosaic
(colour-polarisation cells, lens blur, analyser contrast, shot and read noise, quantisation) and is
inverted by ``polarimetry.sensor.stokes_from_raw``. On the capture-like domain that inversion costs
a detector trained on clean frames far more AP50 than the scene's own shift (docs/detect.md), so a
share of the training frames goes through the same camera: ``simulate_sensor`` and then
``stokes_from_raw``, the one implementation of each direction that the renderer's ``raw/`` output
and every ``--source raw`` reader use. Only the camera model is needed (a capture's
``dataset.json``), no labels of the captures. The detector's frames (``detect train --sensor``) and the
pose crops' frames (``pretrain --sensor``, ``PoseDataset(p_sensor=...)``) go through it alike.

The exposure is drawn per frame, log-uniform over ``EXPOSURE_RANGE`` times the camera's own: the
noise level follows the light that reaches the sensor, which varies between scenes and captures.
Randomness only from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from polarimetry.sensor import CameraModel, simulate_sensor, stokes_from_raw

__all__ = ["EXPOSURE_RANGE", "camera_model", "check_frame_size", "sensor_share", "sensor_roundtrip"]

EXPOSURE_RANGE = (0.5, 2.0)
"""factor on the camera's exposure_e (electrons per radiance unit), drawn log-uniform per frame"""


def camera_model(d: dict | None) -> CameraModel | None:
    """A config's sensor camera (a ``CameraModel`` dict, or None) as the model."""
    return None if d is None else CameraModel.from_dict(d)


def check_frame_size(camera: CameraModel, height: int, width: int, where: str) -> None:
    """ValueError naming ``where`` unless the camera's mosaic cell tiles a (height, width) frame."""
    b = camera.mosaic_pattern.block
    if height % b or width % b:
        raise ValueError(
            f"{where}: the sensor camera's {b}x{b} mosaic cell ({camera.mosaic_pattern.name}) does not "
            f"tile {width}x{height} frames"
        )


def sensor_share(
    p_sensor: float, camera: CameraModel | None, source: str, train: bool, reader, split: str
) -> float:
    """The share of a dataset's draws to simulate (0 unless training), after checking it can be done:
    a share in [0, 1], a camera, clean ``pol`` frames, and frames of ``reader``'s ``split`` (a
    ``DatasetReader``; the first frame's size) that the camera's mosaic tiles. ValueError otherwise."""
    if not 0.0 <= p_sensor <= 1.0:
        raise ValueError(f"p_sensor: expected a share in [0, 1], got {p_sensor}")
    p = float(p_sensor) if train else 0.0
    if p == 0:
        return p
    if camera is None:
        raise ValueError("p_sensor > 0 needs a sensor_camera")
    if source != "pol":  # raw frames already come through a camera
        raise ValueError(
            f"p_sensor > 0 simulates a camera on clean frames: it needs source 'pol', not '{source}'"
        )
    frames = reader.frames(split) if (reader.root / split).is_dir() else []
    if frames:
        c = reader.camera(split, *frames[0])
        check_frame_size(camera, c["height"], c["width"], f"{reader.root / split}")
    return p


def sensor_roundtrip(
    S: np.ndarray,
    camera: CameraModel,
    rng: np.random.Generator,
    exposure: tuple[float, float] = EXPOSURE_RANGE,
) -> np.ndarray:
    """The Stokes image the camera would deliver for a clean one, at a random exposure.

    Args:
        S: clean linear Stokes in radiance units (S0, S1, S2), physical (S0 >= |S12|).
        camera: the target camera (``CameraModel``).
        rng: the noise and the exposure draw.
        exposure: range of the factor on ``camera.exposure_e`` (log-uniform).

    Shape:
        S (3, H, W, 3) -> (3, H, W, C) float32, C = 3 (colour camera) or 1 (mono), as ``--source raw``
        reads a capture.
    """
    lo, hi = exposure
    k = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    cam = dataclasses.replace(camera, exposure_e=camera.exposure_e * k)
    return stokes_from_raw(simulate_sensor(np.asarray(S, np.float64), cam, rng), cam)
