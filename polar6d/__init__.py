"""polar6d: 6D pose estimation of photometrically challenging objects from polarised light."""

__version__ = "0.1.0"
