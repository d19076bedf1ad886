"""Scene configs: a declared pydantic schema, strict YAML loading, defaults, hashing, docs.

``load_config`` accepts a YAML path or a dict and rejects unknown keys, wrong types, out-of-range
values and inconsistent combinations with a ``ConfigError`` whose message starts with the key
path, e.g. ``objects[1].material.preset: unknown preset 'alumnium' (known: ...)``. It is pure;
``datagen.preflight.preflight`` checks what depends on the machine and the mesh files.

Modules: ``types`` (value types: ranges, colours, choices), ``schema`` (the sections, their docs
and cross-checks), ``errors`` (pydantic errors -> key paths), ``loading`` (YAML, validation,
hash), ``docs`` (the key table of scenes/README.md).
"""

from .docs import schema_fields, schema_markdown
from .errors import ConfigError
from .loading import config_hash, load_config, read_yaml
from .schema import (
    BackgroundConfig,
    BlobConfig,
    CameraConfig,
    ColorConfig,
    DatasetConfig,
    DistractorConfig,
    EnvmapConfig,
    LightConfig,
    LightingConfig,
    MaterialConfig,
    ObjectConfig,
    PlacementConfig,
    RenderConfig,
    SceneConfig,
    SensorConfig,
    SkyConfig,
    SoftboxConfig,
    SplitConfig,
    SupportConfig,
    SymmetryConfig,
    camera_intrinsics,
)

__all__ = [
    "BackgroundConfig",
    "BlobConfig",
    "CameraConfig",
    "ColorConfig",
    "ConfigError",
    "DatasetConfig",
    "DistractorConfig",
    "EnvmapConfig",
    "LightConfig",
    "LightingConfig",
    "MaterialConfig",
    "ObjectConfig",
    "PlacementConfig",
    "RenderConfig",
    "SceneConfig",
    "SensorConfig",
    "SkyConfig",
    "SoftboxConfig",
    "SplitConfig",
    "SupportConfig",
    "SymmetryConfig",
    "camera_intrinsics",
    "config_hash",
    "load_config",
    "read_yaml",
    "schema_fields",
    "schema_markdown",
]
