"""The log store -> ingested files -> ``sim_logs`` manifest chain that ``make-dataset`` and
``drive`` follow."""

from __future__ import annotations

import json
from pathlib import Path

from anchortools.provenance import log_store_sources


def _store(path: Path, inputs: list[Path]) -> Path:
    path.mkdir(parents=True)
    (path / "manifest.json").write_text(json.dumps(
        {"format_version": 1, "kind": "logs", "inputs": [{"path": str(p)} for p in inputs]}))
    return path


def _sim(folder: Path, files: list[str], extra: list[str] = ()) -> list[Path]:
    folder.mkdir(parents=True)
    for f in [*files, *extra]:
        (folder / f).write_bytes(b"x")
    eps = [{"file": f, "seed": i} for i, f in enumerate([*files, *extra])]
    (folder / "manifest.json").write_text(json.dumps(
        {"format_version": 1, "kind": "sim_logs", "parameters": {"camera_spec": {"px_per_m": 4}},
         "episodes": eps}))
    return [folder / f for f in files]


def test_sources_group_files_by_folder_with_only_their_ingested_episodes(tmp_path: Path
                                                                         ) -> None:
    a = _sim(tmp_path / "simA", ["e0.mcap", "e1.mcap"], extra=["e2.mcap"])
    b = _sim(tmp_path / "simB", ["e0.mcap"])  # the same file name in another folder
    other = tmp_path / "real"
    other.mkdir()
    (other / "drive.mcap").write_bytes(b"x")
    store = _store(tmp_path / "logs", [*a, *b, other / "drive.mcap"])
    sources, how = log_store_sources([store])
    assert sources is not None and how == "4 ingested input(s)"
    by = {s.folder.name: s for s in sources}
    assert sorted(by) == ["real", "simA", "simB"]
    assert [e["file"] for e in by["simA"].episodes] == ["e0.mcap", "e1.mcap"]  # not e2
    assert [e["file"] for e in by["simB"].episodes] == ["e0.mcap"]
    assert by["real"].manifest is None and by["real"].episodes == []


def test_a_folder_input_takes_all_its_episodes_and_a_broken_chain_says_where(tmp_path: Path
                                                                              ) -> None:
    _sim(tmp_path / "sim", ["e0.mcap"], extra=["e1.mcap"])
    sources, _ = log_store_sources([_store(tmp_path / "logs", [tmp_path / "sim"])])
    assert sources is not None and len(sources[0].episodes) == 2
    sources, how = log_store_sources([tmp_path / "nowhere"])
    assert sources is None and "nowhere" in how and "missing" in how
    gone = _store(tmp_path / "logs2", [tmp_path / "gone.mcap"])
    sources, how = log_store_sources([gone])
    assert sources is None and "1 of the log store's 1 inputs are not found" in how
