"""``DatasetConfig``: the CLI's defaults are its defaults, and the config a dataset's
``info.json`` records rebuilds the same dataset."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import jsonschema
import pyarrow.parquet as pq
import pytest
import typer
from typer.testing import CliRunner

from anchortools.cli.main import app
from anchortools.dataset.augment import ShiftConfig
from anchortools.dataset.build import make_dataset
from anchortools.dataset.config import DEFAULT_MIX, KINDS, DatasetConfig
from anchortools.dataset.images import ImageOptions
from anchortools.errors import InputError
from anchortools.images import ImageSpec, parse_size
from anchortools.testing.stores import write_synthetic_codebook, write_synthetic_stores

SCHEMA = Path(__file__).resolve().parents[1] / "schemas" / "dataset_info.schema.json"
#: make-dataset's options that are DatasetConfig fields under another name
CLI_NAMES = {"speed_limit": "speed_limit_kmh"}


def _cli_defaults() -> dict[str, Any]:
    cmd = typer.main.get_command(app).commands["make-dataset"]  # type: ignore[attr-defined]
    return {p.name: p.default for p in cmd.params}


def test_cli_defaults_are_dataset_configs() -> None:
    cli = _cli_defaults()
    cfg = DatasetConfig()
    fields = {f.name for f in dataclasses.fields(DatasetConfig)}
    for f in fields - {"mix", "log_speed_limits_kmh", "augment", "images"}:
        opt = next(k for k in cli if CLI_NAMES.get(k, k) == f)
        value = cli[opt]
        assert getattr(value, "value", value) == getattr(cfg, f), f
    # no --mix: DatasetConfig's mix; no --augment / --images: none of either
    assert cli["mix"] is None and cfg.mix == DEFAULT_MIX
    assert cli["augment"] is None and cli["images"] is False
    assert cfg.augment is None and cfg.images is None
    # the options of a recovery row and of the stored frames: ShiftConfig's and ImageOptions'
    sc, io = ShiftConfig(), ImageOptions()
    assert (cli["shift_fraction"], cli["shift_max_m"], cli["shift_max_deg"]) == (
        sc.fraction, sc.max_lateral_m, sc.max_yaw_deg)
    assert parse_size(cli["image_size"]) == io.spec.size and cli["crop"] is io.spec.crop
    assert (cli["image_format"].value, cli["image_quality"]) == (io.spec.format, io.spec.quality)
    assert (cli["history_frames"], cli["on_missing_image"].value) == (
        io.history_frames, io.on_missing)


def test_config_resolves_and_refuses() -> None:
    cfg = DatasetConfig(mix="driving=2,dream=2", seed=3)
    assert cfg.mix == {"driving": 2.0, "commentary": 0.0, "vqa": 0.0, "dream": 2.0}
    assert cfg.weights == {"driving": 0.5, "commentary": 0.0, "vqa": 0.0, "dream": 0.5}
    assert list(DatasetConfig().weights) == list(KINDS)
    assert abs(sum(DatasetConfig().weights.values()) - 1.0) < 1e-12
    for bad, word in (({"mix": "dreams=1"}, "--mix"), ({"mix": "driving=0"}, "--mix"),
                      ({"frame": "ned"}, "--frame"), ({"gamma": 0.0}, "--gamma"),
                      ({"top_n": 0}, "--top-n"), ({"max_agents": -1}, "max_agents"),
                      ({"speed_limit_kmh": float("nan")}, "--speed-limit"),
                      ({"rows_per_part": 0}, "rows_per_part"), ({"seed": 1.5}, "seed")):
        with pytest.raises(ValueError, match=word):
            DatasetConfig(**bad)
    with pytest.raises(ValueError, match="unknown dataset config key"):
        DatasetConfig.from_dict({"sead": 1})


def test_every_field_round_trips_through_json() -> None:
    cfg = DatasetConfig(mix={"driving": 1 / 3, "dream": 2 / 3}, seed=11, max_agents=5, top_n=2,
                        gamma=0.3, speed_limit_kmh=90.0, log_speed_limits_kmh={"a": 50.0},
                        rows_per_part=7, frame="carla",
                        augment=ShiftConfig(fraction=0.25, recover_s=1.5),
                        images=ImageOptions(spec=ImageSpec(size=(64, 32), crop=(0, 0.2, 1, 1),
                                                           format="png"),
                                            history_frames=2, on_missing="blank"))
    back = DatasetConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg
    schema = json.loads(SCHEMA.read_text())["properties"]["config"]
    for c in (cfg, DatasetConfig()):
        jsonschema.validate(c.to_dict(), schema)
    # every field differs from its default, so a field to_dict dropped would show above
    default = DatasetConfig()
    for f in dataclasses.fields(DatasetConfig):
        assert getattr(cfg, f.name) != getattr(default, f.name), f.name


def test_a_bad_option_is_an_input_error_naming_the_output(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="--frame") as err:
        make_dataset(tmp_path / "s", tmp_path / "c", tmp_path / "ds", frame="ned")
    assert str(tmp_path / "ds") in str(err.value)
    with pytest.raises(TypeError):
        make_dataset(tmp_path / "s", tmp_path / "c", tmp_path / "ds", sead=1)


def _tables(ds: Path) -> dict[str, Any]:
    return {p.relative_to(ds).as_posix(): pq.read_table(p)
            for p in sorted(ds.glob("*/part-*.parquet"))}


def test_info_config_rebuilds_the_dataset(tmp_path: Path) -> None:
    """make-dataset with every option away from its default; info.json's config is the config
    the flags describe, and a build from it (and the inputs manifest.json names) writes the same
    part files and the same info."""
    write_synthetic_stores(tmp_path, n_logs=5, duration_s=24.0, sample_every=2, seed=7)
    write_synthetic_codebook(tmp_path / "cb")
    ds = tmp_path / "ds"
    res = CliRunner().invoke(app, [
        "make-dataset", str(tmp_path / "samples"), "--codebook", str(tmp_path / "cb"),
        "--logs", str(tmp_path / "logs"), "-o", str(ds), "--mix", "driving=1,vqa=1,dream=2",
        "--seed", "5", "--max-agents", "4", "--top-n", "3", "--gamma", "0.7",
        "--speed-limit", "60", "--rows-per-part", "40", "--frame", "carla",
        "--augment", "shift", "--shift-fraction", "0.3", "--shift-max-m", "1.0",
        "--shift-max-deg", "2.0", "--json"])
    assert res.exit_code == 0, res.output
    info = json.loads((ds / "info.json").read_text())
    cfg = DatasetConfig.from_dict(info["config"])
    assert cfg == DatasetConfig(
        mix={"driving": 1, "vqa": 1, "dream": 2}, seed=5, max_agents=4, top_n=3, gamma=0.7,
        speed_limit_kmh=60.0, rows_per_part=40, frame="carla",
        augment=ShiftConfig(fraction=0.3, max_lateral_m=1.0, max_yaw_deg=2.0))
    assert json.loads(res.stdout)["config"] == info["config"]
    parts = _tables(ds)
    assert sum(t.num_rows for t in parts.values()) == info["rows"] > 0
    assert max(t.num_rows for t in parts.values()) == 40  # rows_per_part took effect
    inputs = json.loads((ds / "manifest.json").read_text())["inputs"]
    again = make_dataset(inputs["samples"]["path"], inputs["codebook"]["path"],
                         tmp_path / "again", cfg, logs_dir=inputs["logs"]["path"])
    assert again == info
    rebuilt = _tables(tmp_path / "again")
    assert rebuilt.keys() == parts.keys()
    for name, table in parts.items():
        assert rebuilt[name].equals(table), name
    # a build without options records the defaults
    plain = make_dataset(tmp_path / "samples", tmp_path / "cb", tmp_path / "plain",
                         logs_dir=tmp_path / "logs")
    assert plain["config"] == DatasetConfig().to_dict() != info["config"]


def test_the_dataset_carries_the_residual_scales_train_reads(tmp_path: Path) -> None:
    """make-dataset --residuals puts residual-stats' flow scales into info.json; a run's
    inputs read them from the dataset alone, and --residuals still overrides them."""
    from anchortools.anchors.residuals import build_residual_stats
    from anchortools.train.inputs import read_inputs

    write_synthetic_stores(tmp_path, n_logs=4, duration_s=14.0, sample_every=4, seed=1)
    write_synthetic_codebook(tmp_path / "cb", k=24)
    build_residual_stats(tmp_path / "samples", tmp_path / "cb", tmp_path / "res")
    scales = json.loads((tmp_path / "res" / "residuals.json").read_text())["scales"]
    res = CliRunner().invoke(app, [
        "make-dataset", str(tmp_path / "samples"), "--codebook", str(tmp_path / "cb"),
        "--residuals", str(tmp_path / "res"), "-o", str(tmp_path / "ds"), "--json"])
    assert res.exit_code == 0, res.output
    info = json.loads((tmp_path / "ds" / "info.json").read_text())
    jsonschema.validate(info, json.loads(SCHEMA.read_text()))
    assert info["residuals"]["scales"] == {k: scales[k] for k in ("residual_std", "full_std")}
    manifest = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert manifest["inputs"]["residuals"]["path"] == str(tmp_path / "res" / "residuals.json")
    # the folder moved away: the dataset alone gives the scales
    (tmp_path / "res").rename(tmp_path / "res_moved")
    shape = read_inputs(tmp_path / "ds").model_shape()
    assert (shape["residual_scale"], shape["full_scale"]) == (scales["residual_std"],
                                                              scales["full_std"])
    # without --residuals: no scales (a run's default of 1)
    make_dataset(tmp_path / "samples", tmp_path / "cb", tmp_path / "plain")
    assert "residual_scale" not in read_inputs(tmp_path / "plain").model_shape()
    # residuals of another codebook are refused, naming the file
    write_synthetic_codebook(tmp_path / "cb2", k=12)
    with pytest.raises(InputError, match="another codebook"):
        make_dataset(tmp_path / "samples", tmp_path / "cb2", tmp_path / "x",
                     residuals_dir=tmp_path / "res_moved")
    assert not (tmp_path / "x").exists()
