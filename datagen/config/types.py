"""Value types of the scene-config schema, as pydantic ``Annotated`` types.

Each non-scalar type carries a ``Kind`` marker: its name is the type column of the docs table
(``x-kind`` in the JSON schema), and an error anywhere inside a ``whole`` value (one number of a
range, one entry of K) is reported at the value's own key, as ``camera.roll: expected a number``.
Cross-checks that fail raise ``fail(...)``: a pydantic error whose ``sub`` names the key below the
validated value (``"obj_id"``, ``"materials[1]"``), joined onto the error's location later.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Annotated, Any

import numpy as np
from pydantic import AfterValidator, BeforeValidator, Field, StrictBool, StrictFloat, StrictInt, StrictStr
from pydantic_core import PydanticCustomError

ERROR_TYPE = "polar6d_config"


def fail(sub: str, reason: str):
    """Raise a validation error ``reason`` at ``sub`` below the value being validated ("" = itself)."""
    raise PydanticCustomError(ERROR_TYPE, "{reason}", {"reason": reason, "sub": sub})


class Kind:
    """Docs name of a value type; ``whole``: errors inside the value are reported at its key;
    ``choices``: the allowed strings listed in the docs (registries are documented where they live)."""

    def __init__(self, name: str, *, whole: bool = False, choices: tuple[str, ...] | None = None):
        self.name, self.whole, self.choices = name, whole, choices

    def __get_pydantic_json_schema__(self, core_schema, handler):
        schema = handler(core_schema)
        schema["x-kind"] = self.name
        if self.choices is not None:
            schema["enum"] = list(self.choices)
        return schema


Float = Annotated[StrictFloat, Field(allow_inf_nan=False)]
Int = StrictInt
Bool = StrictBool
Str = StrictStr


def Choice(names: tuple[str, ...] | Mapping[str, Any], what: str = "value"):  # noqa: N802 - a type
    """A string out of ``names`` (a tuple, listed in the docs, or a registry dict, which is not)."""
    known = tuple(names)

    def check(v: str) -> str:
        if v not in known:
            fail("", f"unknown {what} {v!r} (known: {', '.join(known)})")
        return v

    listed = known if isinstance(names, tuple) else None
    return Annotated[StrictStr, Kind("choice", choices=listed), AfterValidator(check)]


def ChoiceList(names: tuple[str, ...] | Mapping[str, Any], what: str = "value"):  # noqa: N802
    """A non-empty list of ``Choice(names, what)``."""
    item = Choice(names, what)
    listed = tuple(names) if isinstance(names, tuple) else None
    return Annotated[list[item], Kind("str_list", choices=listed), Field(min_length=1)]


def _pair_of_scalar(v: Any) -> Any:
    # a single number means a fixed value: lo = hi
    return v if v is None or isinstance(v, list | tuple) else (v, v)


def _lo_le_hi(v: tuple) -> tuple:
    if v[0] > v[1]:
        fail("", f"lo {v[0]} > hi {v[1]}")
    return v


def Range(*, integer: bool = False, **bounds: float):  # noqa: N802 - a type
    """``[lo, hi]`` (or one number: lo = hi), each end within ``bounds`` (ge, gt, le, lt)."""
    end = Annotated[StrictInt if integer else Float, Field(**bounds)]
    return Annotated[
        tuple[end, ...],
        Kind("int_range" if integer else "range", whole=True),
        Field(min_length=2, max_length=2),
        BeforeValidator(_pair_of_scalar),
        AfterValidator(_lo_le_hi),
    ]


def Vec2(**bounds: float):  # noqa: N802 - a type
    """``[x, y]`` numbers, each within ``bounds``."""
    return Annotated[
        tuple[Annotated[Float, Field(**bounds)], ...],
        Kind("vec2", whole=True),
        Field(min_length=2, max_length=2),
    ]


def Size2(**bounds: int):  # noqa: N802 - a type
    """``[width, height]`` (or ``[height, width]``) in pixels: integers >= 1, within ``bounds``."""
    side = Annotated[StrictInt, Field(ge=1, **bounds)]
    return Annotated[tuple[side, ...], Kind("size2", whole=True), Field(min_length=2, max_length=2)]


def _rgb_pair(v: Any) -> Any:
    if not isinstance(v, list | tuple):
        return v
    if len(v) == 3 and not any(isinstance(x, list | tuple) for x in v):
        return (v, v)  # one colour: lo = hi
    if len(v) != 2:
        fail("", "expected [r, g, b] or [[r, g, b], [r, g, b]]")
    return v


def _rgb_lo_le_hi(v: tuple) -> tuple:
    lo, hi = v
    if any(a > b for a, b in zip(lo, hi)):
        fail("", f"lo {list(lo)} > hi {list(hi)} (per channel)")
    return v


def RGBRange(**bounds: float):  # noqa: N802 - a type
    """Colour range ``[[r, g, b], [r, g, b]]`` (or one ``[r, g, b]``), per channel lo <= hi, within bounds."""
    rgb = Annotated[tuple[Annotated[Float, Field(**bounds)], ...], Field(min_length=3, max_length=3)]
    return Annotated[
        tuple[rgb, ...],
        Kind("rgb_range", whole=True),
        Field(min_length=2, max_length=2),
        BeforeValidator(_rgb_pair),
        AfterValidator(_rgb_lo_le_hi),
    ]


_Row3 = Annotated[list[Float], Field(min_length=3, max_length=3)]
Matrix3 = Annotated[list[_Row3], Kind("matrix3", whole=True), Field(min_length=3, max_length=3)]


def _scalar_map(v: Any) -> dict:
    if not isinstance(v, Mapping):
        fail("", f"expected a mapping, got {type_name(v)}")
    for k, x in v.items():
        if not isinstance(k, str):
            fail("", f"keys must be strings, got {k!r}")
        if not isinstance(x, str | int | float | bool):
            fail(k, f"expected a scalar, got {type_name(x)}")
    return dict(v)


ScalarMap = Annotated[dict[str, Any], Kind("dict"), BeforeValidator(_scalar_map)]

_SPLIT_NAME = re.compile(r"^[a-z][a-z0-9_]*$")


def _split_name(k: Any) -> str:
    if not isinstance(k, str) or not _SPLIT_NAME.match(k):
        fail("", "split names must match [a-z][a-z0-9_]*")
    return k


SplitName = Annotated[Any, AfterValidator(_split_name)]


def non_empty_mapping(v: Any) -> Any:
    """Before-validator of the splits: a mapping with at least one entry."""
    if not isinstance(v, Mapping) or not v:
        fail("", "expected a non-empty mapping {split_name: {scenes, frames_per_scene}}")
    return v


def _rigid(vals: list[float]) -> list[float]:
    T = np.array(vals).reshape(4, 4)
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or not np.allclose(T[3], [0, 0, 0, 1]):
        fail("", "not a rigid 4x4 transform (row-major, t in mm)")
    return vals


_Rigid4x4 = Annotated[
    list[Float], Kind("transform", whole=True), Field(min_length=16, max_length=16), AfterValidator(_rigid)
]
DiscreteSymmetries = Annotated[list[_Rigid4x4], Kind("sym_discrete")]

_Vec3 = Annotated[list[Float], Kind("vec3", whole=True), Field(min_length=3, max_length=3)]


def _axis_offset(v: Any) -> Any:
    if not isinstance(v, Mapping) or set(v) - {"axis", "offset"} or "axis" not in v:
        fail("", "expected {axis: [x, y, z], offset: [x, y, z] (mm)}")
    return {"axis": v["axis"], "offset": v.get("offset", [0.0, 0.0, 0.0])}


def _non_zero_axis(v: dict) -> dict:
    if np.linalg.norm(v["axis"]) < 1e-9:
        fail("axis", "must be non-zero")
    return v


# a BOP continuous symmetry {axis: [3], offset: [3] mm}: rotation axis and a point on it, model frame
_AxisOffset = Annotated[dict[str, _Vec3], BeforeValidator(_axis_offset), AfterValidator(_non_zero_axis)]
ContinuousSymmetries = Annotated[list[_AxisOffset], Kind("sym_continuous")]


def type_name(v: Any) -> str:
    """The YAML-ish name of a value's type for messages (``null`` for None)."""
    return "null" if v is None else type(v).__name__
