"""Work split by log: simulate, ingest and normalize on a two-worker Dask cluster give the same
stores as a plain local run (the README's "Scale" recipe, run as written)."""

from __future__ import annotations

from pathlib import Path

import polars as pl
import pytest
from distributed import Client, LocalCluster, get_task_stream

from anchortools.ingest.pipeline import ingest
from anchortools.normalize.pipeline import normalize


def _table(folder: Path, name: str) -> pl.DataFrame:
    return pl.read_parquet(folder / name / "**" / "*.parquet").sort(pl.all())


@pytest.fixture(scope="module")
def client():
    with (
        LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cluster,
        Client(cluster) as c,
    ):
        yield c


def test_ingest_and_normalize_on_two_dask_workers(
    tmp_path: Path, shared_data: Path, client
) -> None:
    inputs = [
        shared_data / "evo" / "KITTI_00_gt.txt",
        shared_data / "robot_localization" / "test1.bag",
        shared_data / "evo" / "nav2_turtlebot.mcap",
        shared_data / "comma2k19",
    ]
    local_logs, dask_logs = tmp_path / "logs_local", tmp_path / "logs_dask"
    ingest(inputs, local_logs, progress=False)
    with get_task_stream(client) as ts:
        m = ingest(inputs, dask_logs, progress=False, executor=client.get_executor())
    assert len(ts.data) == len(m["inputs"]) == 4  # one task per input, run on the cluster
    assert _table(local_logs, "poses").equals(_table(dask_logs, "poses"))

    local_s, dask_s = tmp_path / "s_local", tmp_path / "s_dask"
    normalize(local_logs, local_s, progress=False)
    with get_task_stream(client) as ts:
        ms = normalize(dask_logs, dask_s, progress=False, executor=client.get_executor())
    assert len(ts.data) == ms["counts"]["logs"] == 4
    assert _table(local_s, "samples").equals(_table(dask_s, "samples"))


def test_simulate_on_two_dask_workers(tmp_path: Path, client) -> None:
    from anchortools.sim.pipeline import simulate

    kw = {"scenario": "highway", "episodes": 2, "seed": 3, "duration": 3.0, "progress": False}
    simulate(tmp_path / "local", **kw)
    with get_task_stream(client) as ts:
        simulate(tmp_path / "dask", executor=client.get_executor(), **kw)
    assert len(ts.data) == 2
    local = sorted((tmp_path / "local").glob("*.mcap"))
    remote = sorted((tmp_path / "dask").glob("*.mcap"))
    assert [p.name for p in local] == [p.name for p in remote] and local
    for a, b in zip(local, remote, strict=True):
        assert a.read_bytes() == b.read_bytes()  # deterministic per seed, wherever it ran
