"""The key reference of the scene config, generated from the schema's JSON schema.

``scenes/README.md`` embeds ``schema_markdown()`` (a test checks it is current).
"""

from __future__ import annotations

import json
from typing import Any

from pydantic import BaseModel

from .schema import SceneConfig

_JSON_TYPES = {"integer": "int", "number": "float", "boolean": "bool", "string": "str"}
_BOUNDS = (("minimum", ">="), ("exclusiveMinimum", ">"), ("maximum", "<="), ("exclusiveMaximum", "<"))


def schema_fields(model: type[BaseModel] = SceneConfig) -> list[tuple[str, str, str, str]]:
    """Every key of the schema: (key path, kind, default as JSON, doc); list items as ``key[]``."""
    schema = model.model_json_schema()
    return _rows(schema, schema.get("$defs", {}), "")


def schema_markdown() -> str:
    """The key reference as a Markdown table (scenes/README.md embeds it)."""
    lines = ["| key | type | default | meaning |", "|---|---|---|---|"]
    for key, kind, dflt, doc in schema_fields():
        lines.append(f"| `{key}` | {kind} | `{dflt}` | {doc.replace('|', '/')} |")
    return "\n".join(lines) + "\n"


def _rows(section: dict, defs: dict, prefix: str) -> list[tuple[str, str, str, str]]:
    rows = []
    for name, prop in section["properties"].items():
        key = f"{prefix}{name}"
        value, nullable = _non_null(prop)
        kind, below = _kind(prop, value, defs)
        if name in section.get("required", ()):
            dflt = "required"
        elif below is not None and kind == "section":
            dflt = "null" if prop["default"] is None else "(section)"
        else:
            dflt = json.dumps(prop["default"])
        rows.append((key, kind + (" or null" if nullable else ""), dflt, _doc(prop["description"], value)))
        if below is not None:
            suffix = {"section": ".", "sections": "[].", "split_map": ".<split>."}[kind]
            rows += _rows(below, defs, f"{key}{suffix}")
    return rows


def _non_null(prop: dict) -> tuple[dict, bool]:
    """The schema of a value without its ``null`` alternative, and whether null is allowed."""
    options = prop.get("anyOf")
    if options is None:
        return prop, False
    return next(o for o in options if o.get("type") != "null"), True


def _kind(prop: dict, value: dict, defs: dict) -> tuple[str, dict | None]:
    """(docs type name, the section schema below it or None)."""
    if "$ref" in value:
        return "section", _deref(value, defs)
    if "$ref" in value.get("items", {}):
        return "sections", _deref(value["items"], defs)
    kind = prop.get("x-kind") or value.get("x-kind")
    if kind == "split_map":
        return kind, _deref(value["additionalProperties"], defs)
    return kind or _JSON_TYPES[value["type"]], None


def _deref(ref: dict, defs: dict) -> dict:
    return defs[ref["$ref"].rsplit("/", 1)[-1]]


def _doc(doc: str, value: dict) -> str:
    """The description, the listed choices and the bounds of a value (of its numbers, for lists)."""
    parts = [doc]
    if "enum" in value:
        parts.append(f"(one of: {', '.join(value['enum'])})")
    numbers: Any = value
    while numbers.get("type") == "array" and "items" in numbers:
        numbers = numbers["items"]
    bounds = [f"{word} {numbers[k]}" for k, word in _BOUNDS if k in numbers]
    if bounds:
        parts.append(f"({', '.join(bounds)})")
    return " ".join(parts)
