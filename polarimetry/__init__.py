"""polarimetry: the physics of polarised light and of the polarisation camera, shared by all of polar6d.

numpy arrays or torch tensors in -> the same kind out; any leading dims; float32 and float64;
autograd through torch. Conventions: see the README's "Conventions" section.
"""

from .features import FrameFeatures, frame_features
from .frames import RayFrames, ray_frames
from .fresnel import (
    brewster_angle,
    rho_diffuse,
    rho_diffuse_max,
    rho_specular,
    zenith_diffuse,
    zenith_specular,
)
from .io import (
    STOKES_CHANNELS,
    VECTOR_CHANNELS,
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
from .priors import InverseModel, inverse_model, normal_priors
from .sensor import (
    CAMERA_PRESETS,
    MONO_RGB_WEIGHTS,
    NOMINAL_ANGLES_DEG,
    PATTERNS,
    CameraModel,
    MosaicPattern,
    demosaic,
    mosaic,
    simulate_sensor,
    stokes_from_raw,
)
from .stokes import aolp, dolp, intensities_from_stokes, stokes_from_intensities
from .vis import (
    aolp_to_rgb,
    contact_sheet,
    dolp_to_rgb,
    mask_to_rgb,
    normals_to_rgb,
    signed_to_rgb,
    tonemap_srgb8,
)

__all__ = [
    "stokes_from_intensities",
    "intensities_from_stokes",
    "dolp",
    "aolp",
    "rho_diffuse",
    "rho_specular",
    "rho_diffuse_max",
    "zenith_diffuse",
    "zenith_specular",
    "brewster_angle",
    "RayFrames",
    "ray_frames",
    "normal_priors",
    "inverse_model",
    "InverseModel",
    "frame_features",
    "FrameFeatures",
    # sensor
    "NOMINAL_ANGLES_DEG",
    "MONO_RGB_WEIGHTS",
    "MosaicPattern",
    "PATTERNS",
    "mosaic",
    "demosaic",
    "CameraModel",
    "CAMERA_PRESETS",
    "simulate_sensor",
    "stokes_from_raw",
    # io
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
    # vis
    "aolp_to_rgb",
    "dolp_to_rgb",
    "signed_to_rgb",
    "normals_to_rgb",
    "mask_to_rgb",
    "tonemap_srgb8",
    "contact_sheet",
]
