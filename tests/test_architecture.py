"""The package layering of the README's architecture section: no import runs upward (checked on the
source, not at run time). ``polar6d.errors`` (the error base class, importing nothing) is open to all."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = {"polarimetry", "datagen", "training", "eval", "polar6d"}
# package -> project packages it may import (module prefixes)
EVERYONE = {"polar6d.errors", "polar6d.cache"}
ALLOWED = {
    "polarimetry": EVERYONE,
    "datagen": EVERYONE | {"polarimetry", "datagen", "polar6d.cli"},
    "eval": EVERYONE | {"polarimetry", "datagen.layout", "datagen.reader", "eval", "polar6d.cli"},
    "training": EVERYONE
    | {"polarimetry", "datagen.layout", "datagen.reader", "eval", "training", "polar6d.cli"},
}


def project_imports(path: Path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        for name in names:
            if name.split(".")[0] in PROJECT:
                yield node.lineno, name


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_no_upward_imports(package):
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for lineno, name in project_imports(path):
            if name.split(".")[0] == package:
                continue
            if name == "polar6d":  # the distribution's version string
                continue
            if not any(name == a or name.startswith(a + ".") for a in ALLOWED[package]):
                bad.append(f"{path.relative_to(ROOT)}:{lineno} imports {name}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("module", ["errors.py", "cache.py"])
def test_modules_open_to_all_import_nothing_of_the_project(module):
    """Every package may import polar6d.errors and polar6d.cache, so they must not pull any of them in."""
    assert list(project_imports(ROOT / "polar6d" / module)) == []


def test_polarimetry_never_imports_pyplot_at_module_level():
    for path in sorted((ROOT / "polarimetry").rglob("*.py")):
        tree = ast.parse(path.read_text())
        for node in tree.body:
            if isinstance(node, ast.Import | ast.ImportFrom):
                mod = node.module if isinstance(node, ast.ImportFrom) else node.names[0].name
                assert "pyplot" not in (mod or ""), f"{path} imports pyplot at import time"
