"""polarimetry: the physics of polarised light and of the polarisation camera, shared by all of polar6d.

numpy arrays or torch tensors in -> the same kind out; any leading dims; float32 and float64;
autograd through torch. Conventions: see the README's "Conventions" section.
"""

from .frames import RayFrames, ray_frames
from .fresnel import (
    brewster_angle,
    rho_diffuse,
    rho_diffuse_max,
    rho_specular,
    zenith_diffuse,
    zenith_specular,
)
from .priors import InverseModel, inverse_model, normal_priors
from .stokes import aolp, dolp, intensities_from_stokes, stokes_from_intensities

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
]
