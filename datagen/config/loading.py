"""Reading a scene config: strict YAML, validation into ``SceneConfig``, the config hash."""

from __future__ import annotations

import copy
import hashlib
import json
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from ..materials import resolve_material
from .errors import ConfigError, config_error
from .schema import MaterialConfig, SceneConfig
from .types import type_name


def read_yaml(path: str | Path) -> Any:
    """Parse a YAML file (safe types only; a repeated key is an error, not a silent overwrite).

    Every problem is a one-line ``ConfigError``: ``FILE: config file not found``, ``FILE: not a
    UTF-8 text file``, or ``FILE:LINE:COL: not valid YAML: ...`` (1-based, from PyYAML's mark).
    """
    import yaml

    class UniqueKeyLoader(yaml.SafeLoader):
        def construct_mapping(self, node, deep=False):
            seen: set = set()
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=True)
                if isinstance(key, str | int | float | bool) and key in seen:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"duplicate key {key!r}", key_node.start_mark
                    )
                seen.add(key)
            return super().construct_mapping(node, deep=deep)

    p = Path(path)
    if not p.is_file():
        raise ConfigError("config file not found", str(p))
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"not a UTF-8 text file (byte {e.start})", str(p)) from None
    except OSError as e:
        raise ConfigError(f"cannot read the config ({e.strerror or e})", str(p)) from None
    try:
        return yaml.load(text, Loader=UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        what = e.problem or e.context or "syntax error"
        if e.problem and e.context:
            what += f" ({e.context})"
        loc = f"{p}:{mark.line + 1}:{mark.column + 1}" if mark is not None else str(p)
        raise ConfigError(f"not valid YAML: {what}", loc) from None
    except yaml.YAMLError as e:
        raise ConfigError(f"not valid YAML: {' '.join(str(e).split())}", str(p)) from None


def load_config(source: str | Path | Mapping, base_dir: str | Path | None = None) -> SceneConfig:
    """A YAML file (``yaml.safe_load``) or a dict -> validated ``SceneConfig``.

    Pure: reads nothing but the YAML file (``datagen.preflight`` checks the mesh files and the
    memory budget). Relative mesh paths resolve against the YAML file's folder (``base_dir`` or the
    current folder for dicts). Raises ``ConfigError`` (message starts with the key path) for any
    problem, and for a missing / unreadable config file.
    """
    if isinstance(source, Mapping):
        data = copy.deepcopy(dict(source))
        base = Path(base_dir) if base_dir is not None else Path.cwd()
        where = "<root>"
    else:
        p = Path(source)
        data = read_yaml(p)
        base = Path(base_dir) if base_dir is not None else p.parent
        if data is None:
            raise ConfigError("empty config", str(p))
        where = str(p)
    if not isinstance(data, Mapping):
        raise ConfigError(f"expected a mapping at the top level, got {type_name(data)}", where)
    try:
        cfg = SceneConfig.model_validate(data, context={"base_dir": base.resolve()})
    except ValidationError as e:
        raise config_error(e, SceneConfig) from None
    for key_path, section in _sections(cfg):
        if isinstance(section, MaterialConfig) and section.allow_depolarising:
            resolve_material(section, key_path)  # warns for a depolarising one, now with its key path
    return cfg


def _sections(section: BaseModel, key_path: str = "") -> Iterator[tuple[str, BaseModel]]:
    """Every section below ``section`` (depth first, in field order) with its key path."""
    for name in type(section).model_fields:
        value = getattr(section, name)
        path = f"{key_path}.{name}" if key_path else name
        items = enumerate(value) if isinstance(value, list) else [(None, value)]
        for i, v in items:
            if isinstance(v, BaseModel):
                sub = path if i is None else f"{path}[{i}]"
                yield sub, v
                yield from _sections(v, sub)


def config_hash(cfg: SceneConfig) -> str:
    """sha256 of the canonical (sorted-keys, compact) JSON of ``cfg.resolved()``."""
    blob = json.dumps(cfg.resolved(), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(blob.encode()).hexdigest()
