"""Soft anchor targets: paper's distance, top-N, weights, ties; the soft-targets command."""

from __future__ import annotations

import json

import numba
import numpy as np
import pyarrow.parquet as pq
import pytest
import typer
from typer.testing import CliRunner

from anchortools.anchors import soft_targets as stm
from anchortools.anchors.codebook import build_codebook
from anchortools.anchors.soft_targets import compute_soft_targets, compute_soft_targets_numpy
from anchortools.cli import soft_targets as cli_st
from anchortools.schema import targets_schema
from anchortools.testing.futures import ego_futures, write_sample_store


def _ref(traj, anchors, top_n, gamma):
    """Independent float64 reference: full distance matrix, stable sort by (d, id)."""
    t64, a64 = traj.astype(np.float64), anchors.astype(np.float64)
    d = np.linalg.norm(t64[:, None] - a64[None], axis=-1).mean(-1)  # (N, K)
    order = np.argsort(d, axis=1, kind="stable")[:, :top_n]
    dist = np.take_along_axis(d, order, 1)
    w = np.exp(-dist / gamma)
    return order, dist, w / w.sum(1, keepdims=True), d


def _data(n=4000, k=60, seed=0):
    traj = ego_futures(n, seed=seed)
    anchors = ego_futures(k, seed=seed + 100, noise=0.3)
    return traj, anchors


@pytest.mark.parametrize("top_n,gamma", [(8, 0.5), (1, 1.0), (5, 0.1), (60, 2.0)])
def test_matches_float64_reference(top_n, gamma):
    traj, anchors = _data()
    st = compute_soft_targets(traj, anchors, top_n=top_n, gamma=gamma)
    ids, dist, w, _ = _ref(traj, anchors, top_n, gamma)
    assert st.topn_ids.dtype == np.int16 and st.topn_weights.dtype == np.float32
    assert st.anchor_id.dtype == np.int16 and st.anchor_dist.dtype == np.float32
    assert np.abs(st.topn_dist - dist).max() <= 1e-5
    assert np.abs(st.anchor_dist - dist[:, 0]).max() <= 1e-5
    np.testing.assert_array_equal(st.topn_ids, ids)
    np.testing.assert_array_equal(st.anchor_id, ids[:, 0])
    assert np.abs(st.topn_weights - w).max() <= 1e-6
    assert np.allclose(st.topn_weights.astype(np.float64).sum(1), 1.0, atol=1e-6)
    assert (np.diff(st.topn_dist, axis=1) >= 0).all()
    assert (np.diff(st.topn_weights, axis=1) <= 1e-7).all()


def test_threaded_slices_match_reference_and_one_thread(monkeypatch):
    # more rows than one kernel call: the slices run on the thread pool
    traj, anchors = _data(n=2 * stm._ROWS + 77, k=40, seed=9)
    st = compute_soft_targets(traj, anchors, top_n=6, gamma=0.4)
    ids, dist, w, _ = _ref(traj, anchors, 6, 0.4)
    np.testing.assert_array_equal(st.topn_ids, ids)
    assert np.abs(st.topn_dist - dist).max() <= 1e-5
    assert np.abs(st.topn_weights - w).max() <= 1e-6
    monkeypatch.setattr(numba.config, "NUMBA_NUM_THREADS", 1)
    one = compute_soft_targets(traj, anchors, top_n=6, gamma=0.4)
    for a, b in zip(st, one, strict=True):
        np.testing.assert_array_equal(a, b)


def test_numpy_reference_agrees_with_kernel():
    traj, anchors = _data(n=3000, seed=4)
    a = compute_soft_targets(traj, anchors)
    b = compute_soft_targets_numpy(traj, anchors)
    np.testing.assert_array_equal(a.topn_ids, b.topn_ids)
    assert np.abs(a.topn_dist - b.topn_dist).max() <= 1e-6
    assert np.abs(a.topn_weights - b.topn_weights).max() <= 1e-6


def test_paper_distance_not_squared():
    # one big miss at one waypoint vs a small miss at every waypoint: the mean of norms
    # prefers the first anchor, the squared flattened distance the second
    traj = np.zeros((1, 4, 2), np.float32)
    a_spike = np.zeros((4, 2), np.float32)
    a_spike[3, 1] = 2.0  # norms 0,0,0,2 -> mean 0.5; squared 4
    a_flat = np.full((4, 2), [0.0, 0.6], np.float32)  # norms 0.6 x4 -> 0.6; squared 1.44
    st = compute_soft_targets(traj, np.stack([a_flat, a_spike]), top_n=2, gamma=1.0)
    assert st.anchor_id[0] == 1
    assert st.topn_dist[0].tolist() == pytest.approx([0.5, 0.6], abs=1e-6)
    assert st.topn_weights[0, 0] == pytest.approx(1 / (1 + np.exp(-0.1)), abs=1e-6)


def test_ties_break_by_lower_anchor_id_and_near_ties_exact():
    traj, anchors = _data(n=500, k=20, seed=2)
    dup = np.concatenate([anchors, anchors[::-1]])  # every anchor twice: exact ties
    st = compute_soft_targets(traj, dup, top_n=6)
    ids, _, _, _ = _ref(traj, dup, 6, stm.DEFAULT_GAMMA)
    np.testing.assert_array_equal(st.topn_ids, ids)
    # ties appear as consecutive equal distances with increasing ids
    same = st.topn_dist[:, 1:] == st.topn_dist[:, :-1]
    assert same.any() and (np.diff(st.topn_ids.astype(int), axis=1)[same] > 0).all()
    # near-ties below float32 resolution (1e-6 m apart) still come out in exact order
    near = np.concatenate([anchors, anchors + np.float32(2e-6)])
    st2 = compute_soft_targets(traj, near, top_n=4)
    _, dist2, _, _ = _ref(traj, near, 4, stm.DEFAULT_GAMMA)
    assert np.abs(st2.topn_dist - dist2).max() <= 1e-5
    assert (st2.topn_dist[:, 1:] >= st2.topn_dist[:, :-1]).all()


def test_bad_arguments():
    traj, anchors = _data(n=10, k=5)
    with pytest.raises(ValueError):
        compute_soft_targets(traj, anchors, top_n=6)
    with pytest.raises(ValueError):
        compute_soft_targets(traj, anchors, gamma=0.0)
    with pytest.raises(ValueError):
        compute_soft_targets(traj[:, :5], anchors)
    empty = compute_soft_targets(traj[:0], anchors, top_n=3)
    assert empty.topn_ids.shape == (0, 3)


def _app():
    app = typer.Typer()
    cli_st.register(app)
    app.command("noop")(lambda: None)
    return app


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("st")
    traj = ego_futures(3000, seed=11)
    write_sample_store(root / "samples", traj, dt=0.25, n_logs=3)
    build_codebook(root / "samples", root / "codebook", k=30, seed=0)
    return root, traj


def test_stage_does_not_import_pandas(store, tmp_path):
    """soft-targets moves numpy and Arrow through buffers: no pandas import (0.3-0.4 s)."""
    import subprocess
    import sys

    root, _ = store
    code = (f"import sys\nfrom anchortools.anchors.soft_targets import build_soft_targets\n"
            f"build_soft_targets({str(root / 'samples')!r}, {str(root / 'codebook')!r}, "
            f"{str(tmp_path / 't')!r})\nprint('pandas' in sys.modules)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "False"
    assert sorted(p.parent.name for p in (tmp_path / "t" / "targets").rglob("*.parquet")) == [
        "log_id=log000", "log_id=log001", "log_id=log002"]


def test_cli_writes_targets(store):
    root, traj = store
    out = root / "targets"
    res = CliRunner().invoke(_app(), ["soft-targets", str(root / "samples"), "--codebook",
                                      str(root / "codebook"), "-o", str(out), "--top-n", "5",
                                      "--gamma", "0.3", "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["n_samples"] == 3000 and summary["logs"] == 3
    assert summary["output"] == str(out.absolute())  # the key every --json document has
    man = json.loads((out / "manifest.json").read_text())
    cb = json.loads((root / "codebook" / "codebook.json").read_text())
    assert man["kind"] == "targets" and man["codebook_sha256"] == cb["anchors_sha256"]
    assert man["top_n"] == 5 and man["gamma"] == 0.3
    files = sorted((out / "targets").rglob("*.parquet"))
    assert [f.parent.name for f in files] == ["log_id=log000", "log_id=log001", "log_id=log002"]
    table = pq.read_table(out / "targets")
    assert table.select(targets_schema(5).names).schema.equals(targets_schema(5), False)
    ids = table.column("sample_id").to_pylist()
    order = np.argsort([int(s.split("-")[1]) for s in ids])
    anchors = np.load(root / "codebook" / "anchors.npy")
    ref_ids, ref_d, ref_w, _ = _ref(traj, anchors, 5, 0.3)
    got_ids = np.array(table.column("topn_ids").to_pylist())[order]
    got_w = np.array(table.column("topn_weights").to_pylist())[order]
    np.testing.assert_array_equal(got_ids, ref_ids)
    assert np.abs(got_w - ref_w).max() <= 1e-6
    got_d = np.array(table.column("anchor_dist").to_pylist())[order]
    assert np.abs(got_d - ref_d[:, 0]).max() <= 1e-5


def test_cli_spec_mismatch_and_bad_top_n(store, tmp_path):
    root, traj = store
    write_sample_store(tmp_path / "other", traj[:200], dt=0.5, n_logs=1)
    res = CliRunner().invoke(_app(), ["soft-targets", str(tmp_path / "other"), "--codebook",
                                      str(root / "codebook"), "-o", str(tmp_path / "t")])
    assert res.exit_code == 2
    msg = res.stderr.strip()
    assert len(msg.splitlines()) == 1 and "other" in msg and "codebook" in msg
    assert not (tmp_path / "t").exists()
    res = CliRunner().invoke(_app(), ["soft-targets", str(root / "samples"), "--codebook",
                                      str(root / "codebook"), "-o", str(tmp_path / "t"),
                                      "--top-n", "31"])
    assert res.exit_code == 2 and "top-n" in res.stderr
    assert not (tmp_path / "t").exists()
