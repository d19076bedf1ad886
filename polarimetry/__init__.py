"""polarimetry: the physics of polarised light and of the polarisation camera, shared by all of polar6d.

numpy arrays or torch tensors in -> the same kind out; any leading dims; float32 and float64;
autograd through torch. Conventions (frames, Stokes, AoLP, mosaic): docs/conventions.md.

The package exports the public names of its modules: each module's ``__all__`` is the one list of
them (``polarimetry.spectral`` stays a module of its own: ``from polarimetry import spectral``).
"""

from . import features, frames, fresnel, io, priors, sensor, stokes, vis
from .features import *  # noqa: F403
from .frames import *  # noqa: F403
from .fresnel import *  # noqa: F403
from .io import *  # noqa: F403
from .priors import *  # noqa: F403
from .sensor import *  # noqa: F403
from .stokes import *  # noqa: F403
from .vis import *  # noqa: F403

__all__ = [
    name for module in (stokes, fresnel, frames, priors, features, sensor, io, vis) for name in module.__all__
]
