"""The four anchor commands on every real driving log in ../shared/data together (KITTI 00,
comma2k19, Argoverse 2, the Husky bag), through the CLI, with a small K."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from anchortools.cli.main import app

runner = CliRunner()
K = 32


def _run(*args: str) -> dict:
    res = runner.invoke(app, [*args, "--json"])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory, shared_data: Path) -> Path:
    out = tmp_path_factory.mktemp("real")
    inputs = [
        shared_data / "evo" / "KITTI_00_gt.txt",
        shared_data / "comma2k19",
        shared_data / "av2-api",
        shared_data / "robot_localization" / "test1.bag",
    ]
    _run("ingest", *map(str, inputs), "-o", str(out / "logs"))
    _run("normalize", str(out / "logs"), "-o", str(out / "samples"))
    _run("build-codebook", str(out / "samples"), "-o", str(out / "codebook"), "-k", str(K))
    cb = str(out / "codebook")
    _run("soft-targets", str(out / "samples"), "--codebook", cb, "-o", str(out / "targets"))
    _run("residual-stats", str(out / "samples"), "--codebook", cb, "-o", str(out / "residuals"))
    return out


def test_every_real_log_contributes_samples(run: Path) -> None:
    logs = json.loads((run / "logs" / "manifest.json").read_text())
    assert logs["counts"]["logs"] == 4 + 1  # KITTI, comma, AV2 scenario + AV2 city_SE3, Husky
    samples = pl.read_parquet(run / "samples" / "samples" / "**" / "*.parquet")
    per_log = dict(samples.group_by("log_id").len().iter_rows())
    assert set(per_log) == {r["log_id"] for r in logs["logs"]}
    assert per_log["KITTI_00_gt"] > 800 and per_log["test1"] > 500
    # plausible speeds: a car on a highway, a car in town, a small robot
    speed = dict(samples.group_by("log_id").agg(pl.col("speed").median()).iter_rows())
    assert 12 < speed["b0c9d2329ad1606b_2018-08-02--08-34-47_40"] < 25  # CAN: 8-20 m/s
    assert 5 < speed["KITTI_00_gt"] < 15
    assert 0.2 < speed["test1"] < 2.5


def test_codebook_covers_the_real_futures(run: Path) -> None:
    anchors = np.load(run / "codebook" / "anchors.npy")
    info = json.loads((run / "codebook" / "codebook.json").read_text())
    assert anchors.shape == (K, 10, 2) and len(info["labels"]) == K
    samples = pl.read_parquet(run / "samples" / "samples" / "**" / "*.parquet")
    fut = np.asarray(samples["future"].to_list(), dtype=np.float64).reshape(-1, 10, 2)
    d = np.linalg.norm(fut[:, None] - anchors[None].astype(np.float64), axis=-1).mean(-1)
    nearest = d.min(1)
    train = (samples["split"] == "train").to_numpy()  # the codebook is fitted on train logs
    assert 0 < train.sum() < len(train) and info["fit"]["fit_split"] == "train"
    cov = info["coverage"]
    assert cov["mean"] == pytest.approx(nearest[train].mean(), abs=1e-4)
    assert cov["p90"] == pytest.approx(np.quantile(nearest[train], 0.9), abs=1e-3)
    assert info["coverage_held_out"]["mean"] == pytest.approx(nearest[~train].mean(), abs=1e-4)
    assert nearest.mean() < 1.0  # 32 anchors cover 2.5 s of real driving to well under a metre
    assert (run / "codebook" / "fan.png").stat().st_size > 10_000
    # soft targets: nearest anchor = an independent argmin, weights exp(-d/gamma) renormalised
    tg = pl.read_parquet(run / "targets" / "targets" / "**" / "*.parquet")
    tg = samples.select("sample_id").join(tg, on="sample_id", how="left", maintain_order="left")
    np.testing.assert_array_equal(tg["anchor_id"].to_numpy(), d.argmin(1))
    gamma = json.loads((run / "targets" / "manifest.json").read_text())["gamma"]
    ids = np.asarray(tg["topn_ids"].to_list())
    w = np.exp(-np.take_along_axis(d, ids, 1) / gamma)
    np.testing.assert_allclose(
        np.asarray(tg["topn_weights"].to_list()), w / w.sum(1, keepdims=True), atol=1e-5
    )


def test_residuals_are_more_compact_than_trajectories(run: Path) -> None:
    scales = json.loads((run / "residuals" / "residuals.json").read_text())["scales"]
    anchors = np.load(run / "codebook" / "anchors.npy").astype(np.float64)
    samples = pl.read_parquet(run / "samples" / "samples" / "**" / "*.parquet")
    samples = samples.filter(pl.col("split") == "train")  # fitted on the train logs only
    fut = np.asarray(samples["future"].to_list(), dtype=np.float64).reshape(-1, 10, 2)
    k = np.linalg.norm(fut[:, None] - anchors[None], axis=-1).mean(-1).argmin(1)
    r = fut - anchors[k]
    assert scales["residual_std_x"] == pytest.approx(r[..., 0].std(), rel=1e-4)
    assert scales["residual_std_y"] == pytest.approx(r[..., 1].std(), rel=1e-4)
    assert scales["full_std_x"] == pytest.approx(fut[..., 0].std(), rel=1e-4)
    assert 0 < scales["ratio"] < 0.3  # the paper's argument, on real logs


def _partitioned_tables(run: Path) -> list[Path]:
    """Every partitioned table the stages wrote: the log store's, samples, targets."""
    tables = [p for p in (run / "logs").iterdir() if p.is_dir() and any(p.glob("log_id=*"))]
    return [*tables, run / "samples" / "samples", run / "targets" / "targets"]


def test_every_store_table_opens_in_the_common_readers(run: Path, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """pandas, pyarrow (hive), polars globs, DuckDB (hive) and Hugging Face ``datasets`` open
    every table of every store with the same rows and a ``log_id`` equal to the folder's."""
    import duckdb
    import pandas as pd
    import pyarrow.parquet as pq

    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    import datasets

    logs = {r["log_id"] for r in json.loads((run / "logs" / "manifest.json").read_text())["logs"]}
    tables = _partitioned_tables(run)
    assert {t.name for t in tables} >= {"poses", "samples", "targets"}
    for table in tables:
        files = sorted(table.rglob("*.parquet"))
        expect: dict[str, int] = {}
        for f in files:  # the independent count: each file's footer, keyed by its folder
            lid = f.parent.name.split("=", 1)[1]
            expect[lid] = expect.get(lid, 0) + pq.ParquetFile(f).metadata.num_rows
        assert set(expect) <= logs and sum(expect.values()) > 0, table
        glob = str(table / "**" / "*.parquet")
        got = {
            "pandas": pd.read_parquet(table)["log_id"].astype(str).value_counts().to_dict(),
            "pyarrow": pd.Series(pq.read_table(table).column("log_id").to_pylist())
            .value_counts().to_dict(),
            "polars": dict(pl.read_parquet(glob, hive_partitioning=True)
                           .group_by("log_id").len().iter_rows()),
            "duckdb": dict(duckdb.sql(f"SELECT log_id, count(*) FROM read_parquet('{glob}', "
                                      "hive_partitioning=true) GROUP BY log_id").fetchall()),
        }
        hf = datasets.load_dataset("parquet", data_files=glob, split="train",
                                   cache_dir=str(tmp_path / "hf"))
        got["datasets"] = pd.Series(hf["log_id"]).value_counts().to_dict()
        for reader, counts in got.items():
            assert {str(k): int(v) for k, v in counts.items()} == expect, (reader, table)
        # every row's log_id inside the file equals the folder it sits in
        for f in files[:3]:
            inside = set(pq.read_table(f, partitioning=None).column("log_id").to_pylist())
            assert inside == {f.parent.name.split("=", 1)[1]}, f
