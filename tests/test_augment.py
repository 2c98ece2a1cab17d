"""Recovery rows (``make-dataset --augment shift``): hand examples of the transform and the rows
it adds to a real build."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from anchortools.cli.main import app
from anchortools.dataset.augment import (
    ShiftConfig,
    draw_shifts,
    recovery_offsets,
    shift_agents,
    shift_window,
)
from anchortools.dataset.build import SHIFT_SUFFIX, make_dataset
from anchortools.dataset.prompts import anchor_suffix
from anchortools.testing.stores import write_synthetic_codebook, write_synthetic_stores

DT, T = 0.25, 10


def _straight(n: int, v: float = 10.0) -> dict[str, np.ndarray]:
    k = np.arange(1, T + 1) * DT * v
    return {
        "future": np.tile(np.stack([k, np.zeros(T)], 1), (n, 1, 1)),
        "history": np.tile(np.stack([-np.arange(4, 0, -1) * DT * v, np.zeros(4)], 1), (n, 1, 1)),
        "target_point": np.tile([10.0, 0.0], (n, 1)),
        "target_point_next": np.tile([20.0, 0.0], (n, 1)),
        "path": np.tile(np.stack([np.arange(1, 21.0), np.zeros(20)], 1), (n, 1, 1)),
        "speed": np.full(n, v),
    }


def _shift(w: dict[str, np.ndarray], d: float, psi: float, **kw: float) -> dict[str, np.ndarray]:
    n = len(w["speed"])
    return shift_window(w["future"], w["history"], w["target_point"], w["target_point_next"],
                        w["path"], np.full(n, d), np.full(n, psi), w["speed"], DT, **kw)


def test_no_shift_is_the_identity() -> None:
    w = _straight(3)
    out = _shift(w, 0.0, 0.0)
    for k in ("future", "history", "target_point", "target_point_next", "path"):
        np.testing.assert_allclose(out[k], w[k], atol=1e-12)


def test_a_lateral_shift_on_a_straight_road_by_hand() -> None:
    """1 m left of a straight expert at 10 m/s: the world moves 1 m right; the label starts at
    the ego, heading straight on, and is back on the expert's line (y = -1) at the horizon,
    following the cubic Hermite 2s^3 - 3s^2 + 1 in between."""
    w = _straight(1)
    out = _shift(w, 1.0, 0.0)
    np.testing.assert_allclose(out["delta"], [[0.0, 1.0]], atol=1e-12)
    np.testing.assert_allclose(out["target_point"], [[10.0, -1.0]], atol=1e-12)
    np.testing.assert_allclose(out["target_point_next"], [[20.0, -1.0]], atol=1e-12)
    np.testing.assert_allclose(out["path"][0, :, 1], -1.0, atol=1e-12)
    np.testing.assert_allclose(out["history"], w["history"], atol=1e-12)  # parallel past
    lab = out["future"][0]
    np.testing.assert_allclose(lab[:, 0], w["future"][0, :, 0], atol=1e-12)
    s = np.arange(1, T + 1) / T
    np.testing.assert_allclose(lab[:, 1], (2 * s**3 - 3 * s**2 + 1) - 1.0, atol=1e-12)
    assert lab[-1, 1] == pytest.approx(-1.0)
    assert abs(lab[0, 1]) < 0.03  # leaves along +x: 2.5 m ahead, 3 cm aside


def test_a_rotation_leaves_the_label_along_the_ego_heading() -> None:
    """Turned 3 degrees left of the road: the world turns 3 degrees right; the label's first
    step points along the ego's own heading (the slope e'(0) = v tan(psi)), its end is the
    expert's end point seen from the turned ego."""
    w = _straight(1)
    psi = math.radians(3.0)
    out = _shift(w, 0.0, psi)
    lab = out["future"][0]
    # the chord to the first waypoint (0.25 s) is within a quarter of psi of +x (the label
    # already curves back toward the road); rotating the expert's path alone would give -psi
    assert abs(math.atan2(lab[0, 1], lab[0, 0])) < 0.25 * psi
    c, s = math.cos(-psi), math.sin(-psi)
    end = w["future"][0, -1]
    np.testing.assert_allclose(lab[-1], [c * end[0] - s * end[1], s * end[0] + c * end[1]],
                               atol=1e-9)
    tp = out["target_point"][0]
    assert tp[1] == pytest.approx(-10.0 * math.sin(psi), abs=1e-9)
    np.testing.assert_allclose(np.hypot(*out["history"][0].T), np.hypot(*w["history"][0].T))


def test_recovery_offsets_meet_their_boundary_conditions() -> None:
    d, psi, v, tau = np.array([1.2]), np.array([0.04]), np.array([20.0]), 2.0
    t = np.linspace(0.0, 3.0, 3001)
    e = recovery_offsets(d, psi, v, t, tau)[0]
    assert e[0] == pytest.approx(1.2)
    slope0 = (e[1] - e[0]) / (t[1] - t[0])
    assert slope0 == pytest.approx(20.0 * math.tan(0.04), rel=1e-2)
    assert abs(e[t >= tau]).max() < 1e-12  # back on the path, and stays there
    i = int(np.searchsorted(t, tau))
    assert abs((e[i] - e[i - 1]) / (t[1] - t[0])) < 1e-2  # with zero slope


def test_agents_move_with_the_world() -> None:
    agents = np.zeros((1, 3, 8), np.float32)
    agents[0, 0] = [20.0, 0.0, 0.0, 5.0, 0.0, 4.5, 1.8, 1]
    agents[0, 1] = [5.0, -3.5, 0.1, 0.0, 2.0, 4.5, 1.8, 1]
    mask = np.array([[True, True, False]])
    psi = 0.1
    out = shift_agents(agents, mask, np.array([[0.0, 1.0]]), np.array([psi]))
    c, s = math.cos(-psi), math.sin(-psi)
    np.testing.assert_allclose(out[0, 0, :2], [c * 20 - s * -1, s * 20 + c * -1], atol=1e-5)
    np.testing.assert_allclose(out[0, 0, 2], -psi, atol=1e-6)
    np.testing.assert_allclose(out[0, 0, 3:5], [c * 5, s * 5], atol=1e-5)
    np.testing.assert_allclose(out[0, 1, 2], 0.0, atol=1e-6)
    np.testing.assert_allclose(out[0, :2, 5:], agents[0, :2, 5:])  # size and category kept
    assert (out[0, 2] == 0).all()  # padding stays padding
    # distances between agents are kept (a rigid transform)
    assert np.hypot(*(out[0, 0, :2] - out[0, 1, :2])) == pytest.approx(
        np.hypot(*(agents[0, 0, :2] - agents[0, 1, :2])), abs=1e-4)


def test_draws_respect_fraction_bounds_and_standing_cars() -> None:
    rng = np.random.default_rng(0)
    u = rng.random((3, 20000))
    speed = np.where(np.arange(20000) % 4 == 0, 0.5, 12.0)
    cfg = ShiftConfig(fraction=0.3, max_lateral_m=1.0, max_yaw_deg=2.0)
    picked, d, psi = draw_shifts(u[0], u[1], u[2], speed, cfg)
    assert not picked[speed < cfg.min_speed].any()
    assert picked[speed >= cfg.min_speed].mean() == pytest.approx(0.3, abs=0.02)
    assert abs(d).max() <= 1.0 and abs(d).max() > 0.99
    assert abs(np.degrees(psi)).max() <= 2.0
    with pytest.raises(ValueError, match="fraction"):
        ShiftConfig(fraction=1.5)


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("aug")
    write_synthetic_stores(root, n_logs=5, duration_s=24.0, sample_every=2, seed=7)
    write_synthetic_codebook(root / "cb")
    return root


def _rows(ds: Path, split: str) -> list[dict]:
    return pq.read_table(ds / split).to_pylist()


def test_make_dataset_adds_recovery_rows_to_train_only(stores: Path, tmp_path: Path) -> None:
    plain = make_dataset(stores / "samples", stores / "cb", tmp_path / "plain",
                         logs_dir=stores / "logs", seed=3)
    cfg = ShiftConfig(fraction=0.5, max_lateral_m=1.0, max_yaw_deg=2.0)
    info = make_dataset(stores / "samples", stores / "cb", tmp_path / "aug",
                        logs_dir=stores / "logs", seed=3, augment=cfg)
    n_shift = info["augment"]["rows"]
    assert n_shift > 0 and plain["augment"] is None
    assert info["rows"] == plain["rows"] + n_shift
    assert info["rows_with_scene"] == plain["rows_with_scene"] + n_shift  # counted like any row
    for split in ("val", "test"):  # evaluation rows are untouched
        assert _rows(tmp_path / "aug", split) == _rows(tmp_path / "plain", split)
    train = _rows(tmp_path / "aug", "train")
    base = {r["sample_id"]: r for r in _rows(tmp_path / "plain", "train")}
    shifted = [r for r in train if r["sample_id"].endswith(SHIFT_SUFFIX)]
    assert len(shifted) == n_shift
    assert len(train) == len(base) + n_shift
    anchors = np.load(stores / "cb" / "anchors.npy").astype(np.float64)
    moved = 0
    for r in shifted:
        assert r["kind"] == "driving" and r["dream_mode"] is None
        src = base[r["sample_id"][: -len(SHIFT_SUFFIX)]]
        assert src["log_id"] == r["log_id"] and src["t0_ns"] == r["t0_ns"]
        lab = np.array(r["trajectory"], np.float64).reshape(-1, 2)
        assert np.allclose(lab, np.array(r["expert_future"]).reshape(-1, 2), atol=1e-6)
        # the label leaves the ego along its heading: the first step is within 3 degrees of +x
        # plus what the expert itself turns in that step
        first = math.degrees(math.atan2(lab[0, 1], lab[0, 0]))
        exp = np.array(src["expert_future"]).reshape(-1, 2)
        assert abs(first - math.degrees(math.atan2(exp[0, 1], exp[0, 0]))) < 3.0
        # the target point moved by at most the shift (1 m) plus the turn over its distance
        tp, tp0 = np.array(r["target_point"]), np.array(src["target_point"])
        bound = 1.0 + np.hypot(*tp0) * math.radians(2.0) + 1e-4
        assert np.hypot(*(tp - tp0)) <= bound
        moved += np.hypot(*(tp - tp0)) > 1e-3
        # the anchor target is the nearest anchor to the recovery label
        dist = np.sqrt(((lab[None] - anchors) ** 2).sum(-1)).mean(-1)
        assert r["anchor_id"] == int(np.argmin(dist))
        assert r["answer"].endswith(anchor_suffix(r["anchor_id"]))
        assert src["speed"] >= cfg.min_speed
    assert moved > 0.9 * len(shifted)
    # same seed, same rows
    again = make_dataset(stores / "samples", stores / "cb", tmp_path / "again",
                         logs_dir=stores / "logs", seed=3, augment=cfg)
    assert again["augment"]["rows"] == n_shift
    assert _rows(tmp_path / "again", "train") == train


def test_cli_augment_shift_and_a_bad_value(stores: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(app, ["make-dataset", str(stores / "samples"), "--codebook",
                              str(stores / "cb"), "-o", str(tmp_path / "ds"), "--augment",
                              "shift", "--shift-fraction", "0.25", "--json"])
    assert res.exit_code == 0, res.output
    info = json.loads((tmp_path / "ds" / "info.json").read_text())
    assert info["augment"]["fraction"] == 0.25 and info["augment"]["rows"] > 0
    res = runner.invoke(app, ["make-dataset", str(stores / "samples"), "--codebook",
                              str(stores / "cb"), "-o", str(tmp_path / "bad"), "--augment",
                              "mirror"])
    assert res.exit_code == 2
    assert "mirror" in res.output
    assert not (tmp_path / "bad").exists()
