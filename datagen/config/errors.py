"""``ConfigError``, and the translation of pydantic's ``ValidationError`` into one.

A pydantic error has a location tuple (``("objects", 1, "material", "preset")``) and a type
(``int_type``, ``greater_than_equal``, ...). ``config_error`` turns the first problem into today's
one-line message: ``objects[1].material.preset: unknown preset 'x' (known: ...)``.
"""

from __future__ import annotations

import types
import typing
from typing import Annotated, Any

from pydantic import BaseModel, ValidationError
from pydantic_core import ErrorDetails

from polar6d.errors import Polar6dError

from .types import ERROR_TYPE, Kind, type_name


class ConfigError(Polar6dError):
    """A bad scene config; ``key_path`` names the key (``camera.K``), ``str()`` starts with it."""


_BOUND_WORDS = {
    "greater_than_equal": ("ge", ">="),
    "greater_than": ("gt", ">"),
    "less_than_equal": ("le", "<="),
    "less_than": ("lt", "<"),
}
_TYPE_WORDS = {
    "int_type": "an integer",
    "float_type": "a number",
    "bool_type": "true or false",
    "string_type": "a string",
    "list_type": "a list",
    "tuple_type": "a list",
    "model_type": "a mapping",
    "dict_type": "a mapping",
}


def config_error(e: ValidationError, root: type[BaseModel]) -> ConfigError:
    """The ``ConfigError`` of the first problem in ``e`` (raised validating ``root``)."""
    err = _first(e.errors())
    key_path, inside, known = _key_path(err["loc"], root)
    if err["type"] == ERROR_TYPE:
        key_path = _join(key_path, err["ctx"]["sub"])
        return ConfigError(err["ctx"]["reason"], key_path or None)
    return ConfigError(_reason(err, inside, known), key_path or None)


def _first(errors: list[ErrorDetails]) -> ErrorDetails:
    # pydantic lists a section's unknown keys after its fields' errors; a section's unknown key is
    # reported first (the outermost one), as a misspelt key usually explains the errors below it
    first = errors[0]
    unknown = [
        err
        for err in errors
        if err["type"] == "extra_forbidden" and tuple(first["loc"][: len(err["loc"]) - 1]) == err["loc"][:-1]
    ]
    return min(unknown, key=lambda err: len(err["loc"])) if unknown else first


def _reason(err: ErrorDetails, inside: bool, known: list[str]) -> str:
    t, v, ctx = err["type"], err["input"], err.get("ctx", {})
    if t == "missing":
        return "required key is missing"
    if t == "extra_forbidden":
        return f"unknown key (known: {', '.join(known)})"
    if t in _TYPE_WORDS:
        if v is None and not inside:
            return "must not be null"
        if t == "int_type" and isinstance(v, float):
            return f"expected an integer, got {v!r}"
        return f"expected {_TYPE_WORDS[t]}, got {type_name(v)} {v!r}"
    if t == "finite_number":
        return f"must be finite, got {v!r}"
    if t in _BOUND_WORDS:
        key, word = _BOUND_WORDS[t]
        bound = ctx[key]
        # bounds of float values are declared as floats: show the value as the float it became
        shown = float(v) if isinstance(bound, float) else v
        return f"must be {word} {bound}, got {shown}"
    if t in ("too_short", "too_long"):
        n = ctx.get("min_length", ctx.get("max_length"))
        if t == "too_short" and n == 1:
            return "must not be empty"
        return f"expected {n} values, got {ctx['actual_length']}"
    return err["msg"]  # pragma: no cover - every type the schema can produce is mapped above


def _join(path: str, sub: str) -> str:
    """``path`` + a key path below it (``"obj_id"``, ``"[2]"``, ``"materials[1]"``)."""
    if not sub:
        return path
    return f"{path}.{sub}" if path and not sub.startswith("[") else f"{path}{sub}"


def _key_path(loc: tuple, root: type[BaseModel]) -> tuple[str, bool, list[str]]:
    """(key path, whether ``loc`` points inside a ``whole`` value, keys of the section holding the
    last key). List indices stay (``objects[1]``), dict keys become keys (``dataset.splits.train``)."""
    path, node, known = "", root, []
    for part in loc:
        if part == "[key]":  # the dict key itself is the problem: the path already names it
            break
        bare, meta = _unwrap(node)
        if any(isinstance(m, Kind) and m.whole for m in meta):
            return path, True, known
        origin, args = typing.get_origin(bare), typing.get_args(bare)
        if isinstance(bare, type) and issubclass(bare, BaseModel):
            known = list(bare.model_fields)
            f = bare.model_fields.get(part)
            node = (
                None if f is None else Annotated[(f.annotation, *f.metadata)] if f.metadata else f.annotation
            )
            path = _join(path, str(part))
        elif origin is list:
            node, path = args[0], f"{path}[{part}]"
        elif origin is dict:
            node, path = args[1], _join(path, str(part))
        else:  # pragma: no cover - the schema has no other containers
            node, path = None, _join(path, str(part))
    return path, False, known


def _unwrap(node: Any) -> tuple[Any, list]:
    """Strip ``Optional`` and ``Annotated``: (bare type, the Annotated metadata found on the way)."""
    meta: list = []
    while True:
        if typing.get_origin(node) is Annotated:
            meta += list(node.__metadata__)
            node = node.__origin__
        elif typing.get_origin(node) in (typing.Union, types.UnionType):
            node = next(a for a in typing.get_args(node) if a is not type(None))
        else:
            return node, meta
