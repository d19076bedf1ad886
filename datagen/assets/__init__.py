"""CAD assets of the dataset generator: the six built-in objects, user meshes, the models/ folder.

- ``builtin``: the seed paper's six objects, procedural (see its docstring for every modelling
  and symmetry decision: the can has no pull tab, the bottle is a thick-walled glass vessel).
- ``model``: ``ObjectModel`` and its BOP ``models_info`` entry (exact diameter via the hull).
- ``io``: ``load_mesh_file`` (any unit -> mm, clear errors), ``write_models`` (PLY + JSONs).
- ``poses``: ``stable_poses`` on a table, ``sample_surface_points``.
- ``geometry``: the building blocks (revolve, loft, sweep, union, crease-split normals).

Render meshes (``ObjectModel.mesh_mm``) carry vertex normals split at sharp creases, so their
vertices are duplicated along creases; ``ObjectModel.solid_mm()`` is the welded, watertight solid.
"""

from datagen.assets.builtin import BUILTIN_OBJECTS, ObjectDef, build_builtin
from datagen.assets.geometry import DEFAULT_CREASE_DEG, crease_normals, finalize, welded
from datagen.assets.io import UNIT_TO_MM, load_mesh_file, ply_bytes, write_models
from datagen.assets.model import (
    ObjectModel,
    diameter_mm,
    model_from_mesh,
    models_info_entry,
)
from datagen.assets.poses import sample_surface_points, stable_poses

__all__ = [
    "BUILTIN_OBJECTS",
    "DEFAULT_CREASE_DEG",
    "UNIT_TO_MM",
    "ObjectDef",
    "ObjectModel",
    "build_builtin",
    "crease_normals",
    "diameter_mm",
    "finalize",
    "load_mesh_file",
    "model_from_mesh",
    "models_info_entry",
    "ply_bytes",
    "sample_surface_points",
    "stable_poses",
    "welded",
    "write_models",
]
