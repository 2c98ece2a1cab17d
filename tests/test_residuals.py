"""residual-stats: per-anchor/step group-by vs float64, scales, and the command."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import typer
from typer.testing import CliRunner

from anchortools.anchors.codebook import build_codebook, load_codebook
from anchortools.anchors.residuals import RESIDUALS_SCHEMA, residual_stats
from anchortools.cli import residual_stats as cli_rs
from anchortools.testing.futures import ego_futures, write_sample_store


def _groupby_ref(traj, anchors):
    t64, a64 = traj.astype(np.float64), anchors.astype(np.float64)
    d = np.linalg.norm(t64[:, None] - a64[None], axis=-1).mean(-1)
    aid = d.argmin(1)
    k, t = anchors.shape[:2]
    mean = np.zeros((k, t, 2))
    std = np.zeros((k, t, 2))
    count = np.zeros(k, int)
    for j in range(k):
        r = t64[aid == j] - a64[j]
        count[j] = len(r)
        if len(r):
            mean[j] = r.mean(0)
            std[j] = r.std(0)
    return aid, count, mean, std


def test_matches_float64_groupby():
    traj = ego_futures(3000, seed=1)
    anchors = ego_futures(25, seed=77, noise=0.5)
    st = residual_stats(traj, anchors)
    aid, count, mean, std = _groupby_ref(traj, anchors)
    np.testing.assert_array_equal(st.anchor_id, aid)
    np.testing.assert_array_equal(st.count, count)
    assert np.abs(st.mean - mean).max() < 1e-9
    assert np.abs(st.std - std).max() < 1e-9
    r = traj.astype(np.float64) - anchors[aid].astype(np.float64)
    assert st.scales["residual_std_x"] == pytest.approx(r[..., 0].std(), rel=1e-9)
    assert st.scales["residual_std_y"] == pytest.approx(r[..., 1].std(), rel=1e-9)
    assert st.scales["residual_std"] == pytest.approx(
        np.sqrt((r[..., 0].var() + r[..., 1].var()) / 2), rel=1e-9)
    f = traj.astype(np.float64)
    assert st.scales["full_std"] == pytest.approx(
        np.sqrt((f[..., 0].var() + f[..., 1].var()) / 2), rel=1e-9)
    assert st.scales["ratio"] == pytest.approx(st.scales["residual_std"] / st.scales["full_std"])


def test_given_ids_are_used_and_empty_anchor_is_zero():
    traj = ego_futures(200, seed=2)
    anchors = np.concatenate([ego_futures(5, seed=3), np.full((1, 10, 2), 1e3, np.float32)])
    st = residual_stats(traj, anchors)
    assert st.count[5] == 0 and (st.mean[5] == 0).all() and (st.std[5] == 0).all()
    ids = np.zeros(200, int)
    st0 = residual_stats(traj, anchors, anchor_id=ids)
    ref = (traj.astype(np.float64) - anchors[0].astype(np.float64)).mean(0)
    np.testing.assert_allclose(st0.mean[0], ref, rtol=1e-12, atol=1e-12)


def _app():
    app = typer.Typer()
    cli_rs.register(app)
    app.command("noop")(lambda: None)
    return app


def test_cli_writes_residuals(tmp_path):
    traj = ego_futures(4000, seed=5)
    write_sample_store(tmp_path / "s", traj, n_logs=2)
    build_codebook(tmp_path / "s", tmp_path / "cb", k=30, seed=0)
    res = CliRunner().invoke(_app(), ["residual-stats", str(tmp_path / "s"), "--codebook",
                                      str(tmp_path / "cb"), "-o", str(tmp_path / "r"), "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    cb = load_codebook(tmp_path / "cb")
    table = pq.read_table(tmp_path / "r" / "residuals" / "part-0.parquet")
    assert table.schema.equals(RESIDUALS_SCHEMA, check_metadata=False)
    assert table.num_rows == 30 * 10
    _, count, mean, std = _groupby_ref(traj, cb.anchors)
    got = table.to_pydict()
    k_ = np.array(got["anchor_id"])
    s_ = np.array(got["step"])
    assert np.abs(np.array(got["mean_x"]) - mean[k_, s_, 0]).max() < 1e-5
    assert np.abs(np.array(got["std_y"]) - std[k_, s_, 1]).max() < 1e-5
    np.testing.assert_array_equal(np.array(got["count"]), count[k_])
    info = json.loads((tmp_path / "r" / "residuals.json").read_text())
    man = json.loads((tmp_path / "r" / "manifest.json").read_text())
    assert man["kind"] == "residuals" and man["codebook_sha256"] == cb.sha256
    assert info["scales"]["ratio"] == pytest.approx(summary["ratio"])
    # the paper's argument: residuals against the nearest anchor are far more compact
    assert info["scales"]["ratio"] < 0.2
    assert (tmp_path / "r" / "residual_hist.png").read_bytes()[:4] == b"\x89PNG"


def test_cli_spec_mismatch(tmp_path):
    traj = ego_futures(600, seed=6)
    write_sample_store(tmp_path / "s", traj, n_logs=1)
    build_codebook(tmp_path / "s", tmp_path / "cb", k=10, seed=0)
    write_sample_store(tmp_path / "s2", traj, dt=0.5, n_logs=1)
    res = CliRunner().invoke(_app(), ["residual-stats", str(tmp_path / "s2"), "--codebook",
                                      str(tmp_path / "cb"), "-o", str(tmp_path / "r")])
    assert res.exit_code == 2 and "dt=0.5" in res.stderr and "cb" in res.stderr
    assert not (tmp_path / "r").exists()
