"""Every store's metadata against its JSON Schema in schemas/, on real outputs of every stage.

The stages run once per module (KITTI 00 ground truth through ingest, normalize, build-codebook,
soft-targets, residual-stats and make-dataset; two short simulated episodes, ingested too), and
each manifest.json / codebook.json / residuals.json / info.json is validated against its schema.
The schemas are held to the code the other way as well: they reject a wrong format_version, a
missing required field and a mistyped value, and their enums are the code's own constants.
"""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from anchortools.anchors import labels as anchor_labels
from anchortools.anchors.codebook import METHODS
from anchortools.cli.main import app
from anchortools.dataset.build import KINDS
from anchortools.dataset.split import SPLITS
from anchortools.normalize import REASONS, TrajectorySpec
from anchortools.normalize.pipeline import NAV_COUNTS
from anchortools.normalize.spec import PATH_SHORT, SMOOTHERS
from anchortools.schema import FORMAT_VERSION
from anchortools.store import file_sha256

SCHEMAS = Path(__file__).resolve().parents[1] / "schemas"
DRAFT = "https://json-schema.org/draft/2020-12/schema"

#: schema file stem -> (store fixture key, file in that store, command that writes it)
DOCUMENTS: dict[str, tuple[str, str, str]] = {
    "log_store.manifest": ("logs", "manifest.json", "ingest"),
    "sample_store.manifest": ("samples", "manifest.json", "normalize"),
    "codebook.manifest": ("codebook", "manifest.json", "build-codebook"),
    "codebook": ("codebook", "codebook.json", "build-codebook"),
    "targets.manifest": ("targets", "manifest.json", "soft-targets"),
    "residuals.manifest": ("residuals", "manifest.json", "residual-stats"),
    "residuals": ("residuals", "residuals.json", "residual-stats"),
    "dataset.manifest": ("dataset", "manifest.json", "make-dataset"),
    "dataset_info": ("dataset", "info.json", "make-dataset"),
    "sim_logs.manifest": ("sim", "manifest.json", "simulate"),
}
#: further outputs that must validate too: (schema stem, store key, file)
EXTRA_DOCUMENTS = [
    ("codebook.manifest", "codebook_init", "manifest.json"),
    ("codebook", "codebook_init", "codebook.json"),
    ("log_store.manifest", "sim_logs", "manifest.json"),
]
#: schemas of this file's author (the two older ones are checked for validity, not for style)
NEW = [s for s in DOCUMENTS if s not in ("log_store.manifest", "dataset_info")]


def _schema(stem: str) -> dict[str, Any]:
    return json.loads((SCHEMAS / f"{stem}.schema.json").read_text())


def _validator(stem: str) -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator(_schema(stem))


def _invoke(args: list[str]) -> None:
    res = CliRunner().invoke(app, [str(a) for a in args])
    assert res.exit_code == 0, (args, res.output, res.exception)


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory, shared_data: Path) -> dict[str, Path]:
    """Every stage run once on KITTI 00's ground-truth poses (K=16)."""
    root = tmp_path_factory.mktemp("stores")
    s = {k: root / k for k in ("logs", "samples", "codebook", "codebook_init", "targets",
                               "residuals", "dataset")}
    _invoke(["ingest", shared_data / "evo" / "KITTI_00_gt.txt", "-o", s["logs"]])
    _invoke(["normalize", s["logs"], "-o", s["samples"]])
    _invoke(["build-codebook", s["samples"], "-o", s["codebook"], "-k", "16"])
    _invoke(["build-codebook", s["samples"], "-o", s["codebook_init"], "--init-from",
             s["codebook"]])
    _invoke(["soft-targets", s["samples"], "--codebook", s["codebook"], "-o", s["targets"]])
    _invoke(["residual-stats", s["samples"], "--codebook", s["codebook"], "-o",
             s["residuals"]])
    _invoke(["make-dataset", s["samples"], "--codebook", s["codebook"], "--logs", s["logs"],
             "-o", s["dataset"]])
    return s


@pytest.fixture(scope="module")
def sim_stores(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Two 3 s simulated episodes (highway, merge) and their log store."""
    pytest.importorskip("highway_env", reason="the sim extra (highway-env) is not installed")
    root = tmp_path_factory.mktemp("sim")
    s = {"sim": root / "sim", "sim_logs": root / "sim_logs"}
    _invoke(["simulate", "-o", s["sim"], "--episodes", "2", "--duration", "3"])
    _invoke(["ingest", s["sim"], "-o", s["sim_logs"]])
    return s


def _folder(key: str, request: pytest.FixtureRequest) -> Path:
    fixture = "sim_stores" if key.startswith("sim") else "stores"
    return request.getfixturevalue(fixture)[key]


def _doc(stem: str, request: pytest.FixtureRequest) -> dict[str, Any]:
    key, name, _ = DOCUMENTS[stem]
    return json.loads((_folder(key, request) / name).read_text())


# ---------------------------------------------------------------------------- the schemas


def test_schema_files_are_draft_2020_12() -> None:
    files = sorted(SCHEMAS.glob("*.json"))
    assert {f.name.removesuffix(".schema.json") for f in files} >= set(DOCUMENTS)
    for f in files:
        schema = json.loads(f.read_text())
        jsonschema.Draft202012Validator.check_schema(schema)
        assert schema["$schema"] == DRAFT, f.name
        assert schema["$id"].endswith(f.name), f.name
        assert schema["type"] == "object" and "required" in schema, f.name
        assert "format_version" in schema["properties"], f.name
        assert schema["properties"]["format_version"] == {"const": FORMAT_VERSION}, f.name


@pytest.mark.parametrize("stem", NEW)
def test_new_schema_style(stem: str) -> None:
    schema = _schema(stem)
    cmd = DOCUMENTS[stem][2]
    assert schema["$id"] == f"anchortools/{stem}.schema.json"
    assert f"`anchortools {cmd}`" in schema["description"]
    # open at the top level: a later field must not break an old reader
    assert schema.get("additionalProperties", True) is not False
    if stem.endswith(".manifest"):
        assert {"format_version", "kind", "anchortools_version", "created",
                "warnings"} <= set(schema["required"])


def test_schema_enums_are_the_codes_constants() -> None:
    cb = _schema("codebook")
    assert cb["$defs"]["label"]["enum"] == list(anchor_labels.LABELS)
    assert cb["properties"]["method"]["enum"] == list(METHODS)
    assert _schema("codebook.manifest")["properties"]["parameters"]["properties"]["method"][
        "enum"] == list(METHODS)
    samples = _schema("sample_store.manifest")["$defs"]
    spec = samples["trajectory_spec"]
    assert spec["required"] == [f.name for f in dataclasses.fields(TrajectorySpec)]
    assert spec["properties"]["smooth"]["enum"] == list(SMOOTHERS)
    assert spec["properties"]["path_short"]["enum"] == list(PATH_SHORT)
    counts = samples["log_counts"]["properties"]
    assert counts["dropped"]["required"] == list(REASONS)
    assert counts["nav"]["required"] == list(NAV_COUNTS)
    ds = _schema("dataset.manifest")["properties"]
    assert ds["parameters"]["properties"]["mix"]["required"] == list(KINDS)
    assert ds["counts"]["required"] == ["rows", *SPLITS]
    pytest.importorskip("highway_env", reason="the sim extra (highway-env) is not installed")
    from anchortools.sim.mcap_writer import TOPICS
    from anchortools.sim.pipeline import DRIVERS, SCENARIO_CHOICES

    sim = _schema("sim_logs.manifest")
    assert sim["properties"]["parameters"]["properties"]["scenario"]["enum"] == list(
        SCENARIO_CHOICES)
    assert sim["$defs"]["scenario"]["enum"] == [c for c in SCENARIO_CHOICES if c != "all"]
    assert sim["$defs"]["driver"]["enum"] == list(DRIVERS)
    assert set(sim["properties"]["topics"]["required"]) == {
        t for t in TOPICS if not t.startswith("/camera")}


# ---------------------------------------------------------------------------- real outputs


@pytest.mark.parametrize("stem", list(DOCUMENTS))
def test_output_validates(stem: str, request: pytest.FixtureRequest) -> None:
    doc = _doc(stem, request)
    errors = [f"{'/'.join(map(str, e.absolute_path))}: {e.message}"
              for e in _validator(stem).iter_errors(doc)]
    assert not errors, errors


@pytest.mark.parametrize(("stem", "key", "name"), EXTRA_DOCUMENTS)
def test_other_outputs_validate(stem: str, key: str, name: str,
                                request: pytest.FixtureRequest) -> None:
    doc = json.loads((_folder(key, request) / name).read_text())
    errors = [f"{'/'.join(map(str, e.absolute_path))}: {e.message}"
              for e in _validator(stem).iter_errors(doc)]
    assert not errors, errors


def test_init_from_codebook_records_its_source(stores: dict[str, Path]) -> None:
    info = json.loads((stores["codebook_init"] / "codebook.json").read_text())
    assert info["init_from"]["anchors_sha256"] == file_sha256(stores["codebook"] / "anchors.npy")
    assert info["n_init"] == 0


@pytest.mark.parametrize("stem", list(DOCUMENTS))
def test_wrong_format_version_is_rejected(stem: str, request: pytest.FixtureRequest) -> None:
    v = _validator(stem)
    doc = _doc(stem, request)
    for bad in (FORMAT_VERSION + 1, 0, str(FORMAT_VERSION), float(FORMAT_VERSION) + 0.5):
        doc["format_version"] = bad
        assert not v.is_valid(doc), bad


@pytest.mark.parametrize("stem", list(DOCUMENTS))
def test_missing_required_field_is_rejected(stem: str, request: pytest.FixtureRequest) -> None:
    v = _validator(stem)
    doc = _doc(stem, request)
    assert v.is_valid(doc)
    required = _schema(stem)["required"]
    assert required
    for field in required:
        broken = {k: val for k, val in doc.items() if k != field}
        assert not v.is_valid(broken), field
    doc["a_later_field"] = {"anything": [1, 2]}
    assert v.is_valid(doc), "the top level must stay open to new fields"


def _set(doc: dict[str, Any], path: tuple[Any, ...], value: Any) -> dict[str, Any]:
    out = copy.deepcopy(doc)
    node = out
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return out


#: (schema, path into the document, a wrong value): each must be rejected
MISTYPED = [
    ("sample_store.manifest", ("counts", "samples"), 935.5),
    ("sample_store.manifest", ("counts", "dropped", "gap"), -1),
    ("sample_store.manifest", ("counts", "commands", "7"), 1),
    ("sample_store.manifest", ("spec", "smooth"), "gaussian"),
    ("sample_store.manifest", ("spec", "steps"), 10.5),
    ("sample_store.manifest", ("inputs", "manifest_sha256"), "xyz"),
    ("codebook.manifest", ("parameters", "method"), "spectral"),
    ("codebook.manifest", ("anchors_sha256",), "A" * 64),
    ("codebook.manifest", ("counts", "anchors"), 0),
    ("codebook", ("labels", 0), "fly"),
    ("codebook", ("coverage", "within_1m"), 1.5),
    ("codebook", ("cluster_sizes", 0), 2.5),
    ("codebook", ("K",), "16"),
    ("targets.manifest", ("top_n",), 0),
    ("targets.manifest", ("gamma",), 0.0),
    ("targets.manifest", ("stats", "top1_weight_mean"), 1.2),
    ("targets.manifest", ("codebook_sha256",), "0" * 63),
    ("residuals.manifest", ("counts", "rows"), 160.5),
    ("residuals", ("thin_anchors",), [1, 1]),
    ("residuals", ("scales", "residual_std"), -0.1),
    ("dataset.manifest", ("parameters", "split"), [0.8, 0.2]),
    ("dataset.manifest", ("parameters", "mix", "sing"), 0.1),
    ("dataset.manifest", ("counts", "val"), -1),
    ("dataset.manifest", ("samples_manifest_kind",), "log_store"),
    ("sim_logs.manifest", ("parameters", "driver"), "robot"),
    ("sim_logs.manifest", ("episodes", 0, "status"), "lost"),
    ("sim_logs.manifest", ("episodes", 0, "yield_share"), 2.0),
    ("sim_logs.manifest", ("counts", "written"), 1.5),
    ("sim_logs.manifest", ("inputs",), ["x.mcap"]),
]


@pytest.mark.parametrize(("stem", "path", "value"), MISTYPED,
                         ids=[f"{s}:{'.'.join(map(str, p))}" for s, p, _ in MISTYPED])
def test_mistyped_value_is_rejected(stem: str, path: tuple[Any, ...], value: Any,
                                    request: pytest.FixtureRequest) -> None:
    v = _validator(stem)
    doc = _doc(stem, request)
    assert v.is_valid(doc)
    assert not v.is_valid(_set(doc, path, value))


def test_sim_episode_status_decides_its_fields(sim_stores: dict[str, Path]) -> None:
    v = _validator("sim_logs.manifest")
    doc = json.loads((sim_stores["sim"] / "manifest.json").read_text())
    ep = doc["episodes"][0]
    assert ep["status"] == "written"
    del ep["messages"]
    assert not v.is_valid(doc), "a written episode needs its message counts"
    ep["status"] = "dropped"
    assert not v.is_valid(doc), "a dropped episode needs its reason"
    ep["reason"] = "ego collided with car 3 at t=1.0 s, 20.0 m/s"
    assert v.is_valid(doc)


# ---------------------------------------------------------------------------- the numbers


def _rows(folder: Path) -> int:
    return sum(pq.ParquetFile(f).metadata.num_rows for f in folder.rglob("*.parquet"))


def test_hashes_and_counts_agree_with_the_files(stores: dict[str, Path]) -> None:
    s = stores
    samples = json.loads((s["samples"] / "manifest.json").read_text())
    cb = json.loads((s["codebook"] / "manifest.json").read_text())
    cbj = json.loads((s["codebook"] / "codebook.json").read_text())
    tg = json.loads((s["targets"] / "manifest.json").read_text())
    rs = json.loads((s["residuals"] / "manifest.json").read_text())
    rj = json.loads((s["residuals"] / "residuals.json").read_text())
    ds = json.loads((s["dataset"] / "manifest.json").read_text())

    n = _rows(s["samples"] / "samples")
    assert samples["counts"]["samples"] == n == sum(v["samples"]
                                                    for v in samples["logs"].values())
    assert samples["inputs"]["manifest_sha256"] == file_sha256(s["logs"] / "manifest.json")
    anchors = np.load(s["codebook"] / "anchors.npy")
    k, t = anchors.shape[:2]
    sha = file_sha256(s["codebook"] / "anchors.npy")
    assert cb["anchors_sha256"] == cbj["anchors_sha256"] == sha
    assert cb["counts"] == {"samples": n, "anchors": k} and cbj["K"] == k == 16
    assert len(cbj["labels"]) == len(cbj["cluster_sizes"]) == len(cbj["nearest_counts"]) == k
    assert sum(cbj["cluster_sizes"]) == sum(cbj["nearest_counts"]) == n
    assert sum(cbj["label_counts"].values()) == k
    assert cb["inputs"]["samples"]["samples_sha256"] == file_sha256(s["samples"] / "samples")
    assert tg["codebook_sha256"] == rs["codebook_sha256"] == rj["codebook_sha256"] == sha
    assert tg["counts"]["samples"] == _rows(s["targets"] / "targets") == n
    assert rs["counts"]["rows"] == _rows(s["residuals"] / "residuals") == k * t
    assert rj["steps"] == t and rj["n_samples"] == n
    assert ds["inputs"]["codebook"]["codebook_json_sha256"] == file_sha256(
        s["codebook"] / "codebook.json")
    assert ds["counts"]["rows"] == sum(_rows(s["dataset"] / sp) for sp in SPLITS
                                       if (s["dataset"] / sp).is_dir())


def test_sim_counts_agree_with_the_files(sim_stores: dict[str, Path]) -> None:
    sim = json.loads((sim_stores["sim"] / "manifest.json").read_text())
    mcaps = sorted(p.name for p in sim_stores["sim"].glob("*.mcap"))
    assert sim["counts"]["written"] == len(mcaps) == 2
    assert [e["file"] for e in sim["episodes"] if e["status"] == "written"] == mcaps
