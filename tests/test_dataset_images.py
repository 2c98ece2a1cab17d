"""``make-dataset --images``: camera frames from the logs materialised into the rows.

A short simulated episode with a camera (PNG frames at 2 Hz) and a real log without one (the
Husky bag) go through ingest -> normalize -> build-codebook -> make-dataset --images; the stored
images are checked against the frames read straight from the MCAP with the ``mcap`` library
and resized with Pillow.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from anchortools.cli.main import app

pytest.importorskip("highway_env")

REAL = "robot_localization/test1.bag"  # no camera


def _ok(args: list[str]) -> None:
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, (args, res.output, res.exception)


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory, shared_data: Path) -> dict[str, Path]:
    r = tmp_path_factory.mktemp("img")
    _ok(["simulate", "-o", str(r / "sim"), "--scenario", "highway", "--episodes", "1",
         "--duration", "10", "--camera"])
    _ok(["ingest", str(shared_data / REAL), str(r / "sim"), "-o", str(r / "logs")])
    _ok(["normalize", str(r / "logs"), "-o", str(r / "samples")])
    _ok(["build-codebook", str(r / "samples"), "-o", str(r / "codebook"), "-k", "8",
         "--n-init", "1"])
    return {"root": r, "sim": r / "sim", "logs": r / "logs", "samples": r / "samples",
            "codebook": r / "codebook"}


def _build(stores: dict[str, Path], name: str, *extra: str) -> Path:
    out = stores["root"] / name
    _ok(["make-dataset", str(stores["samples"]), "--codebook", str(stores["codebook"]),
         "--logs", str(stores["logs"]), "-o", str(out), "--mix", "driving=1", *extra])
    return out


def _rows(ds: Path) -> list[dict]:
    rows: list[dict] = []
    for f in sorted(ds.glob("*/*.parquet")):
        rows.extend(pq.read_table(f).to_pylist())
    return rows


def _mcap_frames(sim: Path) -> dict[int, np.ndarray]:
    """Every logged camera frame of the simulated episode by its header stamp, decoded with the
    mcap library and Pillow (independently of anchortools)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from PIL import Image

    out: dict[int, np.ndarray] = {}
    for f in sorted(sim.glob("*.mcap")):
        with open(f, "rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            topics = ["/camera/front/compressed"]
            for _s, _c, _m, msg in reader.iter_decoded_messages(topics=topics):
                t = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                out[t] = np.asarray(Image.open(io.BytesIO(bytes(msg.data))).convert("RGB"))
    return out


def _pil(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def test_images_match_the_logged_frames(stores: dict[str, Path]) -> None:
    from PIL import Image

    ds = _build(stores, "png", "--images", "--image-size", "64x32", "--image-format", "png")
    info = json.loads((ds / "info.json").read_text())
    rows = _rows(ds)
    frames = _mcap_frames(stores["sim"])
    assert len(frames) >= 15
    sim_rows = [r for r in rows if r["frame_ref"] is not None]
    assert sim_rows and len(sim_rows) == len(rows)  # drop (the default): the bag's rows are gone
    im = info["images"]
    assert im["rows_dropped"] > 0 and im["rows_with_image"] == len(rows) and im["rows_blank"] == 0
    assert im["size"] == [64, 32] and im["format"] == "png"
    assert info["rows"] == len(rows)
    for r in sim_rows:
        ref = r["frame_ref"]
        assert abs(ref["t_ns"] - r["t0_ns"]) <= 100_000_000
        src = frames[ref["t_ns"]]
        want = np.asarray(Image.fromarray(src).resize((64, 32), Image.Resampling.BILINEAR))
        got = _pil(r["image"]["bytes"])
        assert got.shape == (32, 64, 3)
        assert np.abs(got.astype(int) - want.astype(int)).max() <= 1
        assert r["image_missing"] is False


def test_blank_keeps_rows_without_a_frame(stores: dict[str, Path]) -> None:
    plain = _rows(_build(stores, "plain"))
    ds = _build(stores, "blank", "--images", "--image-size", "32x32", "--on-missing-image",
                "blank")
    rows = _rows(ds)
    assert len(rows) == len(plain)
    info = json.loads((ds / "info.json").read_text())
    missing = [r for r in rows if r["frame_ref"] is None]
    assert missing and info["images"]["rows_blank"] == len(missing)
    for r in rows:
        assert r["image_missing"] is (r["frame_ref"] is None)
    for r in missing:
        assert _pil(r["image"]["bytes"]).max() <= 8  # black (JPEG may ring a little)
    # the images change nothing else in a row
    base = {r["sample_id"]: r for r in plain}
    for r in rows:
        b = base[r["sample_id"]]
        assert {k: v for k, v in r.items() if k in b} == b


def test_history_frames_are_the_previous_frames(stores: dict[str, Path]) -> None:
    ds = _build(stores, "hist", "--images", "--image-size", "32x16", "--image-format", "png",
                "--history-frames", "2")
    rows = _rows(ds)
    frames = _mcap_frames(stores["sim"])
    times = np.array(sorted(frames))
    from PIL import Image

    checked = 0
    for r in rows:
        hist = r["history_images"]
        assert len(hist) == 2
        k = int(np.searchsorted(times, r["frame_ref"]["t_ns"]))
        for j, cell in enumerate(hist):  # oldest first
            src = k - 2 + j
            if src < 0:
                assert cell is None
                continue
            want = np.asarray(Image.fromarray(frames[int(times[src])]).resize(
                (32, 16), Image.Resampling.BILINEAR))
            assert np.abs(_pil(cell["bytes"]).astype(int) - want.astype(int)).max() <= 1
            checked += 1
    assert len(rows) >= 3 and checked >= len(rows)


def test_hugging_face_opens_the_image_column(stores: dict[str, Path]) -> None:
    datasets = pytest.importorskip("datasets")
    ds = _build(stores, "hf", "--images", "--image-size", "48x24")
    files = sorted(str(f) for f in (ds / "train").glob("*.parquet"))
    d = datasets.load_dataset("parquet", data_files={"train": files}, split="train")
    d = d.cast_column("image", datasets.Image())
    img = d[0]["image"]
    assert img.size == (48, 24)


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--images", "--image-size", "4x4"], "8 to 4096"),
        (["--images", "--crop", "0.5,0,0.2,1"], "left < right"),
        (["--images", "--augment", "shift"], "needs the top-down ego view"),
    ],
)
def test_bad_image_options_fail_cleanly(stores: dict[str, Path], extra: list[str],
                                        needle: str) -> None:
    out = stores["root"] / "bad"
    res = CliRunner().invoke(app, ["make-dataset", str(stores["samples"]), "--codebook",
                                   str(stores["codebook"]), "--logs", str(stores["logs"]),
                                   "-o", str(out), *extra])
    assert res.exit_code == 2, res.output
    assert needle in res.output
    assert not out.exists()


def test_images_need_frames(stores: dict[str, Path], tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["make-dataset", str(stores["samples"]), "--codebook",
                                   str(stores["codebook"]), "-o", str(tmp_path / "x"),
                                   "--images"])
    assert res.exit_code == 2 and "--images needs --logs" in res.output
    assert not (tmp_path / "x").exists()


def test_inspect_shows_the_frame(stores: dict[str, Path]) -> None:
    from PIL import Image

    from anchortools.dataset.inspect import describe, format_description

    ds = _build(stores, "insp", "--images", "--image-size", "40x20", "--on-missing-image",
                "blank")
    desc = describe(ds, rows=3, plot=stores["root"] / "rows.png")
    ex = desc["examples"]
    assert ex and all(e["image"]["size"] == [40, 20] for e in ex)
    assert all(e["image"]["missing"] is (e["frame_ref"] is None) for e in ex)
    text = format_description(desc)
    assert "images: 40x20 jpeg" in text and "image=40x20" in text
    with Image.open(desc["plot"]) as im:
        w = im.size[0]
    plain = describe(_build(stores, "insp_plain"), rows=0, plot=stores["root"] / "plain.png")
    with Image.open(plain["plot"]) as im:
        assert w > im.size[0]  # the image panels widen the figure


def test_a_patch_run_drives_with_the_logged_camera(stores: dict[str, Path]) -> None:
    """train --vision patch on the images, then drive: the live frames come from the camera the
    simulated logs recorded (found through run -> dataset -> log store -> sim manifest)."""
    import torch

    from anchortools.drive.planners import RunPlanner

    torch.set_num_threads(1)
    ds = _build(stores, "drive_ds", "--images", "--image-size", "64x64")
    run = stores["root"] / "drive_run"
    _ok(["train", str(ds), "-o", str(run), "--vision", "patch", "--scene", "none", "--hidden",
         "32", "--stage1-epochs", "1", "--stage2-epochs", "1", "--batch-size", "64"])
    planner = RunPlanner(str(run))
    assert planner.image_spec is not None and planner.image_spec.size == (64, 64)
    assert planner.camera_how.startswith("the simulated logs' camera"), planner.camera_how
    out = stores["root"] / "drive_out"
    _ok(["drive", str(run), "-o", str(out), "--episodes", "1", "--workers", "1",
         "--time-limit", "3"])
    report = json.loads((out / "metrics.json").read_text())
    assert report["drivers"]["drive_run"]["episodes"] == 1
    assert report["drivers"]["drive_run"]["planner"] == "run"
    assert not [w for w in report.get("warnings", []) if "default camera" in w]


@pytest.fixture(scope="module")
def sim_only(stores: dict[str, Path]) -> dict[str, Path]:
    """A log store of the simulated episode alone (its camera recorded by simulate)."""
    r = stores["root"]
    _ok(["simulate", "-o", str(r / "sim_rb"), "--scenario", "roundabout", "--episodes", "1",
         "--duration", "25", "--camera"])
    _ok(["ingest", str(r / "sim_rb"), "-o", str(r / "logs_sim")])
    _ok(["normalize", str(r / "logs_sim"), "-o", str(r / "samples_sim"), "--split",
         "1,0,0"])
    _ok(["build-codebook", str(r / "samples_sim"), "-o", str(r / "cb_sim"), "-k", "8",
         "--n-init", "1"])
    return {"logs": r / "logs_sim", "samples": r / "samples_sim", "codebook": r / "cb_sim",
            "sim": r / "sim_rb"}


def _rigid(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, float]:
    """``delta, psi`` with ``q = R(-psi) (p - delta)`` (least squares, Kabsch in 2-D)."""
    pc, qc = p - p.mean(0), q - q.mean(0)
    psi = float(np.arctan2((qc[:, 0] * pc[:, 1] - qc[:, 1] * pc[:, 0]).sum(),
                           (qc * pc).sum()))
    c, s = np.cos(psi), np.sin(psi)
    rot = np.array([[c, -s], [s, c]])
    return p.mean(0) - rot @ q.mean(0), psi


def test_recovery_rows_see_their_frame_from_the_shifted_ego(sim_only: dict[str, Path],
                                                           stores: dict[str, Path]) -> None:
    from anchortools.dataset.frame_shift import shift_topdown
    from anchortools.images import ImageSpec, decode_image, materialise

    out = stores["root"] / "shift_img"
    _ok(["make-dataset", str(sim_only["samples"]), "--codebook", str(sim_only["codebook"]),
         "--logs", str(sim_only["logs"]), "-o", str(out), "--mix", "driving=1", "--images",
         "--image-size", "160x160", "--image-format", "png", "--augment", "shift",
         "--shift-fraction", "1"])
    rows = _rows(out)
    by_id = {r["sample_id"]: r for r in rows}
    shifted = [r for r in rows if r["sample_id"].endswith("~shift")]
    assert shifted
    frames = _mcap_frames(sim_only["sim"])
    spec = ImageSpec(size=(160, 160), format="png")
    checked = 0
    for r in shifted:
        base = by_id[r["sample_id"].removesuffix("~shift")]
        assert r["frame_ref"] == base["frame_ref"]
        p = np.asarray(base["path"], np.float64).reshape(-1, 2)
        q = np.asarray(r["path"], np.float64).reshape(-1, 2)
        delta, psi = _rigid(p, q)
        if np.hypot(*delta) < 0.2:
            continue
        src = frames[r["frame_ref"]["t_ns"]]
        want = decode_image(materialise(shift_topdown(src, delta, psi, 4.0, (160.0, 240.0)),
                                        spec))
        got = decode_image(r["image"]["bytes"])
        assert np.abs(got.astype(int) - want.astype(int)).mean() < 1.0
        unshifted = decode_image(base["image"]["bytes"])
        assert np.abs(got.astype(int) - unshifted.astype(int)).mean() > 0.2
        checked += 1
    assert checked >= 3
