"""The package's layering, read from the source (every import, lazy ones inside functions
included): evaluation, driving and the model do not import the trainer, and nothing outside
the CLI imports typer."""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "anchortools"


def _imports(path: Path) -> set[str]:
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
    return out


def _offenders(folders: list[str], banned: str) -> list[str]:
    bad = []
    for folder in folders:
        for path in sorted((PKG / folder).rglob("*.py")):
            hits = [m for m in _imports(path) if m == banned or m.startswith(banned + ".")]
            bad += [f"{path.relative_to(PKG.parent)} imports {m}" for m in hits]
    return bad


def test_eval_drive_and_model_do_not_import_the_trainer() -> None:
    assert _offenders(["evaluate", "drive", "model"], "anchortools.train") == []


def test_only_the_cli_imports_typer() -> None:
    folders = [p.name for p in PKG.iterdir() if p.is_dir() and p.name not in ("cli",
                                                                              "__pycache__")]
    bad = _offenders(folders, "typer")
    bad += [f"{p.name} imports typer" for p in PKG.glob("*.py") if "typer" in _imports(p)]
    assert bad == []


def test_the_checker_sees_a_lazy_import(tmp_path: Path) -> None:
    f = tmp_path / "m.py"
    f.write_text("def f():\n    from anchortools.train.loop import train\n")
    assert "anchortools.train.loop" in _imports(f)


def test_the_pipeline_never_imports_the_test_factories() -> None:
    folders = [p.name for p in PKG.iterdir() if p.is_dir() and p.name not in ("testing",
                                                                              "__pycache__")]
    assert _offenders(folders, "anchortools.testing") == []
