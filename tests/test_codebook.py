"""build-codebook: the folder, coverage vs float64, determinism, errors, labels, refit."""

from __future__ import annotations

import json

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from anchortools.anchors import labels as L
from anchortools.anchors.codebook import AnchorCodebook, build_codebook, load_codebook
from anchortools.cli import build_codebook as cli_bc
from anchortools.errors import InputError
from anchortools.store import file_sha256
from anchortools.testing.futures import MANEUVERS, ego_futures, write_sample_store


def _app():
    app = typer.Typer()
    cli_bc.register(app)
    app.command("noop")(lambda: None)
    return app


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("cb")
    traj = ego_futures(6000, seed=3)
    write_sample_store(root / "samples", traj, dt=0.25, n_logs=2)
    res = CliRunner().invoke(_app(), ["build-codebook", str(root / "samples"), "-o",
                                      str(root / "cb"), "-k", "40", "--seed", "1", "--json"])
    assert res.exit_code == 0, res.output
    return root, traj, json.loads(res.stdout)


def test_folder_contents_and_coverage(built):
    root, traj, summary = built
    cb = load_codebook(root / "cb")
    info = cb.info
    assert cb.anchors.shape == (40, 10, 2) and cb.anchors.dtype == np.float32
    assert cb.sha256 == file_sha256(root / "cb" / "anchors.npy") == summary["anchors_sha256"]
    man = json.loads((root / "cb" / "manifest.json").read_text())
    assert man["kind"] == "codebook" and man["anchors_sha256"] == cb.sha256
    assert man["inputs"]["samples"]["manifest_sha256"] == file_sha256(
        root / "samples" / "manifest.json")
    assert info["spec"]["steps"] == 10 and info["spec"]["dt"] == 0.25
    assert info["K"] == 40 and info["seed"] == 1 and info["n_samples"] == 6000
    for f in ("fan.png", "coverage.png"):
        assert (root / "cb" / f).read_bytes()[:4] == b"\x89PNG"
    # coverage under the paper's distance, recomputed in float64
    a64 = cb.anchors.astype(np.float64)
    d = np.linalg.norm(traj.astype(np.float64)[:, None] - a64[None], axis=-1).mean(-1)
    near = d.min(axis=1)
    cov = info["coverage"]
    assert cov["mean"] == pytest.approx(near.mean(), abs=1e-5)
    assert cov["p90"] == pytest.approx(np.quantile(near, 0.9), abs=1e-5)
    assert cov["within_1m"] == pytest.approx((near <= 1.0).mean(), abs=2e-4)
    assert sum(info["nearest_counts"]) == 6000
    np.testing.assert_array_equal(info["nearest_counts"], np.bincount(d.argmin(1), minlength=40))
    # inertia = scikit-learn's definition (squared flattened distance to the nearest centre)
    sq = ((traj.reshape(len(traj), -1)[:, None].astype(np.float64)
           - a64.reshape(40, -1)[None]) ** 2).sum(-1)
    assert info["inertia"] == pytest.approx(sq.min(1).sum(), rel=1e-7)
    assert sum(info["cluster_sizes"]) == 6000 and min(info["cluster_sizes"]) > 0
    assert set(info["labels"]) <= set(L.LABELS) and len(info["labels"]) == 40
    # the synthetic mix has every maneuver; a 40-anchor codebook should find most kinds
    assert {"stop", "turn_left", "turn_right", "keep_lane_cruise"} <= set(info["labels"])
    assert len(MANEUVERS) == 8


def test_same_seed_bit_identical(built, tmp_path):
    root, _, summary = built
    build_codebook(root / "samples", tmp_path / "again", k=40, seed=1)
    assert (tmp_path / "again" / "anchors.npy").read_bytes() == (
        root / "cb" / "anchors.npy").read_bytes()
    assert load_codebook(tmp_path / "again").sha256 == summary["anchors_sha256"]


def test_too_few_and_too_few_distinct(tmp_path):
    traj = ego_futures(50, seed=0)
    write_sample_store(tmp_path / "small", traj, n_logs=1)
    res = CliRunner().invoke(_app(), ["build-codebook", str(tmp_path / "small"), "-o",
                                      str(tmp_path / "o1"), "-k", "100"])
    assert res.exit_code == 2 and "50 samples" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "o1").exists()
    dup = np.repeat(traj[:5], 40, axis=0)
    write_sample_store(tmp_path / "dup", dup, n_logs=1)
    res = CliRunner().invoke(_app(), ["build-codebook", str(tmp_path / "dup"), "-o",
                                      str(tmp_path / "o2"), "-k", "10"])
    assert res.exit_code == 2 and "distinct" in res.stderr and not (tmp_path / "o2").exists()


def test_existing_output_refused_and_overwrite(built):
    root, _, _ = built
    res = CliRunner().invoke(_app(), ["build-codebook", str(root / "samples"), "-o",
                                      str(root / "cb"), "-k", "40"])
    assert res.exit_code == 2 and "overwrite" in res.stderr


def test_init_from_refit_and_mismatch(built, tmp_path):
    root, traj, _ = built
    out = build_codebook(root / "samples", tmp_path / "refit", init_from=root / "cb", seed=9)
    assert out["K"] == 40
    # refitting a converged codebook on the same data hardly moves it
    a0 = load_codebook(root / "cb").anchors
    a1 = load_codebook(tmp_path / "refit").anchors
    assert np.abs(a1 - a0).max() < 0.05
    write_sample_store(tmp_path / "t8", traj[:500, :8], dt=0.25, n_logs=1)
    with pytest.raises(InputError, match="T=10"):
        build_codebook(tmp_path / "t8", tmp_path / "x", init_from=root / "cb")
    with pytest.raises(InputError, match="K=40"):
        build_codebook(root / "samples", tmp_path / "y", init_from=root / "cb", k=20)


def test_minibatch_streams_and_is_close_to_lloyd(built, tmp_path):
    root, _, _ = built
    mb = build_codebook(root / "samples", tmp_path / "mb", k=40, method="minibatch", seed=1)
    lloyd = json.loads((root / "cb" / "codebook.json").read_text())
    # both state the anchors' frame and units, as a run's copy of codebook.json does
    mb_json = json.loads((tmp_path / "mb" / "codebook.json").read_text())
    assert (lloyd["frame"], lloyd["units"]) == (mb_json["frame"], mb_json["units"]) \
        == ("rep103", "m")
    assert mb["inertia"] <= 1.15 * lloyd["inertia"]
    assert mb["coverage"]["mean"] <= 1.15 * lloyd["coverage"]["mean"]


def test_load_codebook_detects_tampering(built, tmp_path):
    import shutil

    root, _, _ = built
    shutil.copytree(root / "cb", tmp_path / "cb")
    a = np.load(tmp_path / "cb" / "anchors.npy")
    np.save(tmp_path / "cb" / "anchors.npy", a + 1)
    with pytest.raises(InputError, match="sha256"):
        load_codebook(tmp_path / "cb")


def test_estimator_api():
    traj = ego_futures(2000, seed=8)
    est = AnchorCodebook(n_anchors=16, seed=0).fit(traj)
    assert est.anchors_.shape == (16, 10, 2) and est.centers_.shape == (16, 20)
    assert est.labels_.shape == (2000,) and est.cluster_sizes_.sum() == 2000
    pred = est.predict(traj[:50])
    d = np.linalg.norm(traj[:50, None].astype(np.float64) - est.anchors_[None], axis=-1).mean(-1)
    np.testing.assert_array_equal(pred, d.argmin(1))
    with pytest.raises(ValueError):
        AnchorCodebook(n_anchors=16, method="nope").fit(traj)


# --- maneuver labels on analytic anchors --------------------------------------------------

DT, T = 0.25, 10
TS = DT * np.arange(1, T + 1)


def _const(v, a=0.0):
    s = np.maximum(v * TS + 0.5 * a * TS**2, 0)
    if a < 0:  # stop when speed reaches 0
        t_stop = -v / a
        s = np.where(t_stop > TS, s, v * t_stop + 0.5 * a * t_stop**2)
    return np.stack([s, np.zeros(T)], -1)


def _arc(v, radius, sign):
    th = v * TS / radius
    return np.stack([radius * np.sin(th), sign * radius * (1 - np.cos(th))], -1)


def _lane_change(v, offset, dur=2.5):
    u = np.clip(TS / dur, 0, 1)
    return np.stack([v * TS, offset * u * u * (3 - 2 * u)], -1)


@pytest.mark.parametrize(
    "anchor,label",
    [
        (_const(10.0), "keep_lane_cruise"),
        (_const(10.0, 0.5), "keep_lane_cruise"),
        (_const(8.0, 2.0), "accelerate"),
        (_const(12.0, -3.0), "brake"),
        (_const(4.0, -4.0), "stop"),
        (np.zeros((T, 2)), "stop"),
        (_arc(6.0, 15.0, 1), "turn_left"),
        (_arc(6.0, 15.0, -1), "turn_right"),
        (_lane_change(12.0, 3.5), "lane_change_left"),
        (_lane_change(12.0, -3.5), "lane_change_right"),
        (_arc(15.0, 300.0, 1), "keep_lane_cruise"),  # a gentle curve is not a turn
    ],
)
def test_labels_on_analytic_anchors(anchor, label):
    assert L.label_anchor(anchor, DT) == label


def test_label_thresholds_are_edges():
    # an arc's last segment points at theta_T * (1 - 1/(2T)); put it just below / above 20 deg
    radius = 20.0
    for deg, lab in ((19.0, "keep_lane_cruise"), (21.0, "turn_left")):
        theta_end = np.deg2rad(deg) / (1 - 1 / (2 * T))
        v = theta_end * radius / TS[-1]
        a = _arc(v, radius, 1)
        assert L.anchor_kinematics(a, DT)["heading_change"] == pytest.approx(np.deg2rad(deg))
        assert L.label_anchor(a, DT) == lab
    # end speed just above / below the stop threshold
    assert L.label_anchor(_const(0.6), DT) == "keep_lane_cruise"
    assert L.label_anchor(_const(0.4), DT) == "stop"
    # mean acceleration just inside / outside +-1 m/s^2
    assert L.label_anchor(_const(10.0, 0.9), DT) == "keep_lane_cruise"
    assert L.label_anchor(_const(10.0, 1.1), DT) == "accelerate"
    assert L.label_anchor(_const(10.0, -1.1), DT) == "brake"


def test_progress_lines_count_the_seeding_runs_then_the_iterations(tmp_path, monkeypatch):
    """Off a terminal, build-codebook's progress lines count the seeding runs against
    --n-init, then the Lloyd iterations against --max-iter, each line further than the last."""
    import re
    from itertools import pairwise

    from anchortools.progress import EVERY_ENV

    write_sample_store(tmp_path / "s", ego_futures(3000, seed=5), dt=0.25, n_logs=2)
    monkeypatch.setenv(EVERY_ENV, "0.000000001")  # a line at every update
    res = CliRunner().invoke(_app(), ["build-codebook", str(tmp_path / "s"), "-o",
                                      str(tmp_path / "cb"), "-k", "30", "--n-init", "5",
                                      "--max-iter", "40", "--json"])
    assert res.exit_code == 0, res.output
    iterations = json.loads(res.stdout)["iterations"]
    line = re.compile(r"^(k-means init|k-means): ([\d,]+)/([\d,]+) (runs|iterations) \(")
    seen = [m.groups() for m in map(line.match, res.stderr.splitlines()) if m]
    assert seen, res.stderr
    phases = [p for p, *_ in seen]
    n_init = phases.count("k-means init")
    assert n_init and phases == ["k-means init"] * n_init + ["k-means"] * (len(phases) - n_init)
    for name, total, last in (("k-means init", 5, 5), ("k-means", 40, iterations)):
        rows = [(int(d.replace(",", "")), int(t), u) for p, d, t, u in seen if p == name]
        counts = [d for d, _, _ in rows]
        assert {t for _, t, _ in rows} == {total}  # counted against the budget
        assert {u for _, _, u in rows} == {"runs" if name == "k-means init" else "iterations"}
        # every line but the phase's closing one counts further than the one before
        assert all(a < b for a, b in pairwise(counts[:-1])), counts
        assert counts[-1] == max(counts) == last and min(counts) >= 1
        if name == "k-means init":
            assert counts[:-1] == list(range(1, 6))  # one line per run, none at 0
    assert 1 <= iterations <= 40
