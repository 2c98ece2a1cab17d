"""Atomic output folders, manifests and their version check."""

from __future__ import annotations

import json

import pytest

from anchortools.errors import CompatibilityError, InputError
from anchortools.store import OutputDir, read_manifest, safe_id, write_manifest


def test_failed_stage_leaves_nothing(tmp_path) -> None:
    out = tmp_path / "store"
    with pytest.raises(RuntimeError), OutputDir(out) as tmp:
        (tmp / "half.parquet").write_bytes(b"x")
        raise RuntimeError("boom")
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_overwrite_replaces_and_refuses_without_flag(tmp_path) -> None:
    out = tmp_path / "store"
    with OutputDir(out) as tmp:
        write_manifest(tmp, "log_store", counts={"logs": 1})
    with pytest.raises(InputError, match="exists and is not empty"):
        OutputDir(out)
    with OutputDir(out, overwrite=True) as tmp:
        write_manifest(tmp, "log_store", counts={"logs": 2})
    assert read_manifest(out, "log_store")["counts"] == {"logs": 2}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]


def test_unknown_version_is_refused_naming_both(tmp_path) -> None:
    (tmp_path / "manifest.json").write_text(json.dumps({"format_version": 99, "kind": "x"}))
    with pytest.raises(CompatibilityError, match=r"format_version 99.*reads format_version 1"):
        read_manifest(tmp_path)
    with pytest.raises(InputError, match=r"no manifest\.json"):
        read_manifest(tmp_path / "nope")


def test_safe_id() -> None:
    assert (
        safe_id("b0c9d2329ad1606b|2018-08-02--08-34-47/40")
        == "b0c9d2329ad1606b_2018-08-02--08-34-47_40"
    )
    assert safe_id("..") == "log"
