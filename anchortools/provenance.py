"""Where a log store's data came from: follow its ``manifest.json`` inputs to the files it
ingested and the ``sim_logs`` manifests of the folders that hold them (written by
``simulate``). One chain for every stage that asks whether its data was simulated, with which
episodes and which camera (``make-dataset --augment shift --images``, ``drive``)."""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["SimSource", "log_store_sources", "read_json_or_none"]


def read_json_or_none(path: Path) -> dict[str, Any] | None:
    """A JSON object file's content, or None where it is missing, damaged or not an object."""
    try:
        out = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return out if isinstance(out, dict) else None


@dataclass(frozen=True)
class SimSource:
    """One folder of files a log store ingested: its ``sim_logs`` manifest (None: the folder
    was not written by ``simulate``) and the manifest's episodes the store ingested."""

    folder: Path
    files: tuple[Path, ...]
    manifest: dict[str, Any] | None
    episodes: list[dict[str, Any]] = field(default_factory=list)


def log_store_sources(log_dirs: Iterable[Path]) -> tuple[list[SimSource] | None, str]:
    """The folders the log stores ``log_dirs`` ingested their files from, each with its
    ``sim_logs`` manifest: ``(sources, how)``. ``sources`` is None when the chain breaks (a
    store without a manifest, an input that is not found from here; ``how`` says where);
    ``how`` otherwise counts the ingested inputs."""
    files: set[Path] = set()
    for ld in dict.fromkeys(Path(d) for d in log_dirs):
        lm = read_json_or_none(ld / "manifest.json")
        if lm is None:
            return None, f"log store {ld} is missing"
        for rec in lm.get("inputs") or []:
            if isinstance(rec, dict) and rec.get("path"):
                files.add(Path(rec["path"]))
    missing = sorted(str(f) for f in files if not f.exists())
    if missing:  # e.g. paths recorded relative to another working directory
        return None, (f"{len(missing)} of the log store's {len(files)} inputs are not found "
                      f"from here (e.g. {missing[0]})")
    by_folder: dict[Path, list[Path]] = {}
    for f in sorted(files):
        by_folder.setdefault(f if f.is_dir() else f.parent, []).append(f)
    out = []
    for folder, fs in sorted(by_folder.items()):
        sim = read_json_or_none(folder / "manifest.json")
        if sim is not None and sim.get("kind") != "sim_logs":
            sim = None
        names = {f.name for f in fs}
        whole = folder in fs  # the folder itself was the input
        eps = [ep for ep in (sim or {}).get("episodes") or []
               if whole or ep.get("file") in names]
        out.append(SimSource(folder, tuple(fs), sim, eps))
    return out, f"{len(files)} ingested input(s)"
