"""Every third-party package the library imports is declared in pyproject.toml (a dependency
or an extra), so a fresh install of the project has what its modules import."""

from __future__ import annotations

import ast
import importlib.metadata as md
import re
import sys
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

REPO = Path(__file__).resolve().parents[1]


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _declared() -> set[str]:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    reqs = [*project["dependencies"],
            *(r for extra in project["optional-dependencies"].values() for r in extra)]
    return {_norm(re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0]) for r in reqs}


def _imported() -> dict[str, set[str]]:
    """Top-level module -> the files importing it (every import, at any depth)."""
    out: dict[str, set[str]] = {}
    for path in (REPO / "anchortools").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top not in sys.stdlib_module_names and top not in ("anchortools", "__future__"):
                    out.setdefault(top, set()).add(str(path.relative_to(REPO)))
    return out


def test_every_imported_package_is_declared() -> None:
    declared, dists = _declared(), md.packages_distributions()
    imported = _imported()
    assert {"numpy", "pyarrow", "ruamel", "apsw"} <= set(imported)  # the scan sees imports
    missing = {}
    for top, files in imported.items():
        # an installed module names its distribution; one that is not installed (an optional
        # extra) must be declared under its own name
        names = {_norm(d) for d in dists.get(top, [])} or {_norm(top)}
        if not names & declared:
            missing[top] = sorted(files)
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"
