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


def _geometry(spec: dict) -> dict[str, int | None]:
    """The sample store's ego-frame geometry columns and their (x, y) points per row (None: a
    single point, ``[2]``)."""
    return {"history": spec["history_steps"], "future": spec["steps"],
            "path": spec["path_points"], "target_point": None, "target_point_next": None}


def _independent_windows(run: Path, ids: list[str], spec: dict) -> dict[str, np.ndarray]:
    """``history`` and ``future`` of the samples ``ids`` computed here from the log store's
    poses (linear interpolation in time, the pose at t0 as origin and heading; the spec does
    not smooth), without anchortools' own code: what format 1 stored flat."""
    import pyarrow.parquet as pq

    poses = pq.read_table(run / "logs" / "poses").to_pandas()
    poses["log_id"] = poses["log_id"].astype(str)
    dt, t_steps, h_steps = spec["dt"], spec["steps"], spec["history_steps"]
    out: dict[str, list[np.ndarray]] = {"history": [], "future": []}
    for sid in ids:
        log, seg, t0 = sid.rsplit(":", 2)
        g = poses[(poses.log_id == log) & (poses.segment == int(seg))].sort_values("t_ns")
        ts = (g.t_ns.to_numpy() - int(t0)) / 1e9
        x, y = g.x.to_numpy(), g.y.to_numpy()
        yaw = np.unwrap(g.yaw.to_numpy())
        x0, y0, yaw0 = np.interp(0.0, ts, x), np.interp(0.0, ts, y), np.interp(0.0, ts, yaw)
        for name, tq in (("future", dt * np.arange(1, t_steps + 1)),
                         ("history", -dt * np.arange(h_steps, 0, -1))):
            dx, dy = np.interp(tq, ts, x) - x0, np.interp(tq, ts, y) - y0
            c, s_ = np.cos(yaw0), np.sin(yaw0)
            out[name].append(np.stack([c * dx + s_ * dy, -s_ * dx + c * dy], -1))
    return {k: np.stack(v) for k, v in out.items()}


def test_geometry_columns_are_nested_with_metadata_in_every_reader(
        run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every ego-frame geometry column of the sample store is a nested fixed-size list of shape
    (points, 2) (a target point: [2]) carrying unit / frame / shape / layout field metadata;
    pandas, pyarrow (hive), polars, DuckDB (hive) and Hugging Face ``datasets`` all read it as
    (rows, points, 2) with the same values, and those values are the poses' own ego-frame
    windows computed here (row-major, the flat ``x0, y0, x1, y1, ...`` of format 1)."""
    import duckdb
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    from anchortools.schema import FORMAT_VERSION, xy_numpy

    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    import datasets

    manifest = json.loads((run / "samples" / "manifest.json").read_text())
    assert manifest["format_version"] == FORMAT_VERSION == 2
    spec = manifest["spec"]
    assert spec["smooth"] == "none"  # so the independent windows below are the stored ones
    geometry = _geometry(spec)
    table = run / "samples" / "samples"
    glob = str(table / "**" / "*.parquet")
    files = sorted(table.rglob("*.parquet"))

    # the contract on every file's own schema, and on the hive dataset's
    for schema in [*(pq.read_schema(f) for f in files), pq.read_table(table).schema]:
        with_meta = {f.name for f in schema if f.metadata and b"unit" in f.metadata}
        assert with_meta == set(geometry), with_meta
        for name, points in geometry.items():
            field = schema.field(name)
            meta = {k.decode(): v.decode() for k, v in field.metadata.items()}
            assert meta["unit"] == "m"
            assert meta["frame"] == "ego at t0, ROS REP-103: x forward, y left"
            want = [2] if points is None else [points, 2]
            assert json.loads(meta["shape"]) == want and meta["layout"], (name, meta)
            if points is None:
                assert field.type == pa.list_(pa.float32(), 2), (name, field.type)
            else:
                inner = field.type.value_type
                assert (pa.types.is_fixed_size_list(field.type) and field.type.list_size == points
                        and pa.types.is_fixed_size_list(inner) and inner.list_size == 2
                        and inner.value_type == pa.float32()), (name, field.type)
    # the other stores' tables hold no (x, y) column
    for other in _partitioned_tables(run):
        if other != table:
            schema = pq.read_table(other).schema
            assert not [f.name for f in schema if f.metadata and b"unit" in f.metadata], other

    # every reader, rows ordered by sample_id
    pa_t = pq.read_table(table).sort_by("sample_id")
    ids = pa_t.column("sample_id").to_pylist()
    n = len(ids)
    pdf = pd.read_parquet(table).sort_values("sample_id")
    pldf = pl.read_parquet(glob, hive_partitioning=True).sort("sample_id")
    hf = datasets.load_dataset("parquet", data_files=glob, split="train",
                               cache_dir=str(tmp_path / "hf")).sort("sample_id")
    hf_np = hf.with_format("numpy")
    con = duckdb.connect()
    rel = f"read_parquet('{glob}', hive_partitioning=true)"
    for name, points in geometry.items():
        shape = (n, 2) if points is None else (n, points, 2)
        # pyarrow: flattened twice (xy_numpy), and Arrow's own nested lists
        ref = (pa_t.column(name).combine_chunks().flatten().to_numpy().reshape(n, 2)
               if points is None else xy_numpy(pa_t.column(name)))
        assert ref.shape == shape and ref.dtype == np.float32, name
        np.testing.assert_array_equal(np.asarray(pa_t.column(name).to_pylist(), np.float32), ref)
        got = {
            "pandas": np.stack([np.stack(list(v)) if points else np.asarray(v)
                                for v in pdf[name]]),
            "polars": pldf[name].to_numpy(),
            "datasets": np.asarray(hf_np[name]),
        }
        if points is not None:
            assert pldf.schema[name] == pl.Array(pl.Float32, (points, 2)), pldf.schema[name]
            assert hf.features[name] == datasets.List(
                datasets.List(datasets.Value("float32"), length=2), length=points), name
            # DuckDB reads Parquet's lists (Parquet has no fixed size): T lists of 2 per row
            types = con.sql(f"SELECT DISTINCT typeof({name}), len({name}), "
                            f"list_distinct(list_transform({name}, lambda p: len(p))) "
                            f"FROM {rel}").fetchall()
            assert types == [("FLOAT[][]", points, [2])], types
        rows = con.sql(f"SELECT {name} FROM {rel} ORDER BY sample_id").fetchall()
        got["duckdb"] = np.asarray([r[0] for r in rows], np.float32)
        for reader, arr in got.items():
            assert arr.shape == shape, (reader, name, arr.shape)
            np.testing.assert_array_equal(arr.astype(np.float32), ref, err_msg=f"{reader} {name}")

    # the values: every log's windows, recomputed from its poses (a stride through the rows)
    pick = list(range(0, n, max(1, n // 400)))
    want = _independent_windows(run, [ids[i] for i in pick], spec)
    for name in ("future", "history"):
        stored = xy_numpy(pa_t.column(name))[pick].astype(np.float64)
        np.testing.assert_allclose(stored, want[name], atol=2e-3, err_msg=name)
    path = xy_numpy(pa_t.column("path")).astype(np.float64)
    np.testing.assert_allclose(path[:, 0], 0.0, atol=1e-6)  # path[0] is the ego at t0
