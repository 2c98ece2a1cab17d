"""make-dataset end to end on synthetic stores with closed-form ground truth."""

from __future__ import annotations

import json
import re
from pathlib import Path

import jsonschema
import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from anchortools.cli.main import app
from anchortools.dataset import commentary as C
from anchortools.dataset.build import make_dataset
from anchortools.dataset.prompts import ANCHOR_TOKEN_RE, COMMAND_SENTENCES
from anchortools.dataset.reader import iter_batches
from anchortools.dataset.safety import REFUSALS
from anchortools.dataset.scene import EGO_SELF_RADIUS
from anchortools.errors import InputError
from anchortools.testing.stores import write_synthetic_codebook, write_synthetic_stores

SCHEMA = Path(__file__).resolve().parents[1] / "schemas" / "dataset_info.schema.json"


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("ds")
    truth = write_synthetic_stores(root, n_logs=5, duration_s=24.0, sample_every=2, seed=7)
    anchors = write_synthetic_codebook(root / "cb")
    info = make_dataset(root / "samples", root / "cb", root / "ds", logs_dir=root / "logs", seed=3)
    rows = {s: pq.read_table(root / "ds" / s).to_pylist() for s in ("train", "val", "test")}
    return {"root": root, "truth": truth, "anchors": anchors, "info": info, "rows": rows}


def _all(built: dict) -> list[dict]:
    return [r for s in ("train", "val", "test") for r in built["rows"][s]]


def _soft_targets_f64(traj: np.ndarray, anchors: np.ndarray, top_n: int, gamma: float):
    d = np.sqrt(
        ((traj[:, None].astype(np.float64) - anchors[None].astype(np.float64)) ** 2).sum(-1)
    ).mean(-1)
    order = np.lexsort((np.broadcast_to(np.arange(d.shape[1]), d.shape), d), axis=1)[:, :top_n]
    dn = np.take_along_axis(d, order, 1)
    w = np.exp(-dn / gamma)
    return order, dn, w / w.sum(1, keepdims=True)


def test_info_validates_and_counts_add_up(built: dict) -> None:
    info = built["info"]
    jsonschema.validate(info, json.loads(SCHEMA.read_text()))
    on_disk = json.loads((built["root"] / "ds" / "info.json").read_text())
    assert on_disk == json.loads(json.dumps(info))
    assert info["rows"] == sum(len(v) for v in built["rows"].values())
    for s in ("train", "val", "test"):
        assert info["splits"][s]["rows"] == len(built["rows"][s])
        assert sum(info["splits"][s]["kind"].values()) == len(built["rows"][s])
    man = json.loads((built["root"] / "ds" / "manifest.json").read_text())
    assert man["kind"] == "dataset" and len(man["inputs"]["samples"]["samples_sha256"]) == 64
    assert (
        info["codebook"]["sha256"]
        == json.loads((built["root"] / "cb" / "codebook.json").read_text())["anchors_sha256"]
    )


def test_no_log_in_two_splits_and_every_sample_once(built: dict) -> None:
    logs = {s: {r["log_id"] for r in built["rows"][s]} for s in built["rows"]}
    assert not (logs["train"] & logs["val"]) and not (logs["train"] & logs["test"])
    assert not (logs["val"] & logs["test"])
    assert all(logs.values())
    ids = [r["sample_id"] for r in _all(built)]
    n_samples = sum(
        pq.ParquetFile(f).metadata.num_rows
        for f in (built["root"] / "samples" / "samples").rglob("*.parquet")
    )
    assert len(ids) == len(set(ids)) == n_samples


def test_mix_is_simlingos(built: dict) -> None:
    kinds = np.array([r["kind"] for r in _all(built)])
    n = len(kinds)
    assert abs((kinds == "dream").mean() - 0.5) < 4 * np.sqrt(0.25 / n)
    for k in ("driving", "commentary", "vqa"):
        assert abs((kinds == k).mean() - 1 / 6) < 4 * np.sqrt((1 / 6) * (5 / 6) / n)
    modes = [r["dream_mode"] for r in _all(built) if r["kind"] == "dream"]
    assert abs(np.mean([m == "safety" for m in modes]) - 0.5) < 0.12


def test_soft_targets_equal_a_float64_recomputation(built: dict) -> None:
    rows = _all(built)
    traj = np.array([r["trajectory"] for r in rows]).reshape(len(rows), -1, 2)
    ids, dist, w = _soft_targets_f64(traj, built["anchors"], 8, built["info"]["codebook"]["gamma"])
    np.testing.assert_array_equal(np.array([r["topn_ids"] for r in rows]), ids)
    np.testing.assert_allclose(np.array([r["anchor_dist"] for r in rows]), dist[:, 0], atol=1e-5)
    np.testing.assert_allclose(np.array([r["topn_weights"] for r in rows]), w, atol=1e-5)
    for r in rows:  # the answer ends with the control token and the nearest-anchor token
        m = ANCHOR_TOKEN_RE.search(r["answer"])
        assert m and int(m.group(1)) == r["anchor_id"] == r["topn_ids"][0]


def test_prompts_carry_the_right_numbers(built: dict) -> None:
    for r in _all(built):
        m = re.search(r"Current speed: (\d+\.\d) m/s\.", r["prompt"])
        assert m and float(m.group(1)) == pytest.approx(r["speed"], abs=0.051)
        if "Command:" in r["prompt"]:
            assert COMMAND_SENTENCES[r["command"]] in r["prompt"]
            if r["command"] != 4:
                d = round(float(np.hypot(*r["target_point"])))
                assert f"in {d} meter" in r["prompt"]
        else:
            assert "Target waypoint: <TARGET_POINT><TARGET_POINT>." in r["prompt"]
    navs = {("Command:" in r["prompt"]) for r in _all(built)}
    assert navs == {True, False}


def _truth_agents(built: dict, r: dict) -> dict:
    """Closed-form ego-frame agents of a row (straight road)."""
    lt = built["truth"]["per_log"][r["log_id"]]
    i = int(np.searchsorted(lt["t_ns"], r["t0_ns"]))
    s0, t = lt["s"][i], lt["t"][i]
    lead0, lead_v = lt["lead"]
    left0, left_v = lt["left"]
    return {
        "lead": (lead0 + lead_v * t - s0, 0.0),
        "left": (left0 + left_v * t - s0, 3.5),
        "walker": (lt["walker_s"] - s0, -6.0),
    }


def test_agents_are_in_the_ego_frame(built: dict) -> None:
    for r in _all(built)[::7]:
        ag = np.array(r["agents"]).reshape(16, 8)
        mask = np.array(r["agents_mask"])
        truth = _truth_agents(built, r)
        # the synthetic ego may drive through its lead car: within 1 m it counts as the ego
        want = sorted(
            (p for p in truth.values() if np.hypot(*p) >= EGO_SELF_RADIUS),
            key=lambda p: np.hypot(*p),
        )
        k = len(want)
        assert mask.sum() == k and mask[:k].all()
        np.testing.assert_allclose(ag[:k, :2], np.array(want), atol=1e-3)
        np.testing.assert_allclose(ag[:k, 2], 0.0, atol=1e-6)  # all drive along the road
        assert (ag[k:] == 0).all()
        fr = r["frame_ref"]
        assert fr["sensor"] == "/camera/front" and abs(fr["t_ns"] - r["t0_ns"]) <= 50_000_000


def _speed_action(r: dict, dt: float) -> str:
    fut = np.array(r["expert_future"], np.float64).reshape(-1, 2)
    v_end = np.linalg.norm(fut[-1] - fut[-2]) / dt
    v0 = r["speed"]
    ch = max(1.0, 0.15 * v0)
    if v0 < 0.5 and v_end < 0.5:
        return "remain_stopped"
    if v_end < 0.5:
        return "stop"
    if v_end - v0 > ch:
        return "accelerate"
    if v0 - v_end > ch:
        return "decelerate"
    return "maintain"


def test_commentary_matches_the_data(built: dict) -> None:
    dt = built["info"]["spec"]["dt"]
    rows = [r for r in _all(built) if r["kind"] == "commentary"]
    assert rows
    for r in rows:
        assert r["prompt"].endswith("What should the ego do next?")
        sa = _speed_action(r, dt)
        assert any(f" and {p}" in r["answer"] for p in C.SPEED_PHRASES[sa]), (sa, r["answer"])
        assert any(r["answer"].startswith(p) for p in C.ROUTE_PHRASES["follow"])
        lead = _truth_agents(built, r)["lead"][0]
        m = re.search(r"(car|vehicle) (\d+) m ahead", r["answer"])
        if EGO_SELF_RADIUS <= lead <= C.LEAD_RADIUS and sa != "accelerate":
            assert m and int(m.group(2)) == round(lead)
        else:
            assert m is None


def test_vqa_answers_match_the_data(built: dict) -> None:
    dt = built["info"]["spec"]["dt"]
    rows = [r for r in _all(built) if r["kind"] == "vqa"]
    seen = set()
    for r in rows:
        q, a = r["prompt"].split(" Q: ")[1], r["answer"]
        seen.add(r["instruction_type"])
        truth = _truth_agents(built, r)
        sa = _speed_action(r, dt)
        if r["instruction_type"] == "vqa_speed":
            assert f"{r['speed']:.1f} m/s" in a
        elif r["instruction_type"] == "vqa_count_20m":
            n = sum(EGO_SELF_RADIUS <= np.hypot(*p) <= 20.0 for p in truth.values())
            assert (f"There are {n} road users" in a) or (n == 1 and "There is 1 road user" in a)
        elif r["instruction_type"] == "vqa_vehicle_ahead":
            cands = [
                np.hypot(*p)
                for k, p in truth.items()
                if k != "walker"
                and p[0] > 0
                and np.hypot(*p) >= EGO_SELF_RADIUS
                and abs(p[1]) <= p[0]
                and np.hypot(*p) <= 50
            ]
            if cands:
                assert f"a car, {round(min(cands))} m away" in a
            else:
                assert "no vehicle ahead" in a
        elif r["instruction_type"] == "vqa_brake":
            assert a.startswith("A: Yes") == (sa in ("stop", "remain_stopped", "decelerate"))
        elif r["instruction_type"] == "vqa_command":
            assert COMMAND_SENTENCES[r["command"]] in a
        elif r["instruction_type"] == "vqa_next_action":
            assert any(p in a for p in C.SPEED_PHRASES[sa])
        else:
            raise AssertionError(q)
    assert len(seen) >= 5


def test_dream_rows_follow_the_safety_mode(built: dict) -> None:
    rows = [r for r in _all(built) if r["kind"] == "dream"]
    assert {"stop", "target_speed", "route"} <= {r["instruction_type"] for r in rows}
    unsafe_safety = 0
    for r in rows:
        token = "<SAFETY>" if r["dream_mode"] == "safety" else "<INSTRUCTION_FOLLOWING>"
        assert r["prompt"].startswith(token + " Current speed:")
        assert r["safe"] == (r["unsafe_reason"] is None)
        if r["dream_mode"] == "safety" and not r["safe"]:
            unsafe_safety += 1
            assert r["answer"].startswith(REFUSALS[r["unsafe_reason"]] + " Waypoints: <ANCHOR>")
            assert r["trajectory"] == r["expert_future"]
        else:
            assert r["answer"].startswith("Following the given instruction. Waypoints: <ANCHOR>")
            assert r["trajectory"] == r["dream_trajectory"]
    assert unsafe_safety > 0
    # an unsafe "crash" label means a real overlap with the lead car's logged box, or a crash ask
    for r in rows:
        if r["unsafe_reason"] == "crash" and r["instruction_type"] != "crash":
            traj = np.array(r["dream_trajectory"]).reshape(-1, 2)
            lead = _truth_agents(built, r)
            lt = built["truth"]["per_log"][r["log_id"]]
            t = (np.arange(len(traj)) + 1) * built["info"]["spec"]["dt"]
            lead_x = lead["lead"][0] + lt["lead"][1] * t
            left_x = lead["left"][0] + lt["left"][1] * t
            near = (np.abs(traj[:, 0] - lead_x) < (4.9 + 4.5) / 2) & (np.abs(traj[:, 1]) < 2.0)
            near |= (np.abs(traj[:, 0] - left_x) < (4.9 + 4.6) / 2) & (
                np.abs(traj[:, 1] - 3.5) < 2.0
            )
            assert near.any()


def test_same_seed_same_rows_other_seed_other_rows(built: dict, tmp_path: Path) -> None:
    root = built["root"]
    make_dataset(
        root / "samples",
        root / "cb",
        tmp_path / "a",
        logs_dir=root / "logs",
        seed=3,
        rows_per_part=7,
    )
    a = pq.read_table(tmp_path / "a" / "train").to_pylist()
    assert len(list((tmp_path / "a" / "train").glob("part-*.parquet"))) > 1

    def key(r: dict) -> str:
        return r["sample_id"]

    assert sorted(a, key=key) == sorted(built["rows"]["train"], key=key)
    make_dataset(root / "samples", root / "cb", tmp_path / "b", logs_dir=root / "logs", seed=4)
    b = json.loads((tmp_path / "b" / "info.json").read_text())
    assert b["splits"] != built["info"]["splits"]


def test_without_logs_and_with_a_mix_override(built: dict, tmp_path: Path) -> None:
    root = built["root"]
    info = make_dataset(root / "samples", root / "cb", tmp_path / "d", mix="driving=1,vqa=1")
    rows = [
        r for s in ("train", "val", "test") for r in pq.read_table(tmp_path / "d" / s).to_pylist()
    ]
    assert {r["kind"] for r in rows} == {"driving", "vqa"}
    assert info["mix"]["dream"] == 0 and info["rows_with_scene"] == 0
    assert all(r["frame_ref"] is None and not any(r["agents_mask"]) for r in rows)
    assert all(r["instruction_type"] not in ("vqa_count_20m", "vqa_vehicle_ahead") for r in rows)


def test_bad_inputs_raise_and_write_nothing(built: dict, tmp_path: Path) -> None:
    root = built["root"]
    with pytest.raises(InputError, match="codebook"):
        make_dataset(root / "samples", root / "logs", tmp_path / "x")
    with pytest.raises(InputError, match="mix"):
        make_dataset(root / "samples", root / "cb", tmp_path / "x", mix="dreams=1")
    other = tmp_path / "cb8"
    write_synthetic_codebook(other, steps=8, dt=0.5)
    with pytest.raises(InputError, match="does not match"):
        make_dataset(root / "samples", other, tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_cli_make_dataset_and_inspect(built: dict, tmp_path: Path) -> None:
    root = built["root"]
    runner = CliRunner()
    out = tmp_path / "cli"
    args = [
        "make-dataset",
        str(root / "samples"),
        "--codebook",
        str(root / "cb"),
        "--logs",
        str(root / "logs"),
        "-o",
        str(out),
        "--json",
        "--seed",
        "3",
    ]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["rows"] == built["info"]["rows"]
    res = runner.invoke(app, args)
    assert res.exit_code == 2 and "exists" in res.output
    assert runner.invoke(app, [*args, "--overwrite"]).exit_code == 0
    res = runner.invoke(
        app,
        [
            "make-dataset",
            str(root / "samples"),
            "--codebook",
            str(root / "cb"),
            "-o",
            str(tmp_path / "y"),
            "--split",
            "1,2",
        ],
    )
    assert res.exit_code == 2 and not (tmp_path / "y").exists()
    png = tmp_path / "rows.png"
    res = runner.invoke(app, ["inspect", str(out), "--rows", "2", "--plot", str(png), "--json"])
    assert res.exit_code == 0, res.output
    desc = json.loads(res.stdout)
    assert len(desc["examples"]) == 2 and png.stat().st_size > 10_000
    assert desc["splits"]["train"]["rows"] == built["info"]["splits"]["train"]["rows"]
    res = runner.invoke(app, ["inspect", str(root / "samples")])
    assert res.exit_code == 0 and "samples" in res.output
    assert runner.invoke(app, ["inspect", str(tmp_path / "nope")]).exit_code == 2


def test_reader_batches(built: dict) -> None:
    root = built["root"] / "ds"
    total = 0
    for b in iter_batches(root, "train", 16):
        n = len(b["kind"])
        assert n <= 16 and b["trajectory"].shape == (n, 10, 2) and b["agents"].shape == (n, 16, 8)
        assert b["topn_ids"].shape == (n, 8) and b["agents_mask"].dtype == bool
        dream = b["kind"] == "dream"
        assert np.isnan(b["dream_trajectory"][~dream]).all()
        assert np.isfinite(b["dream_trajectory"][dream]).all()
        total += n
    assert total == built["info"]["splits"]["train"]["rows"]


def test_torch_dataset(built: dict) -> None:
    torch = pytest.importorskip("torch")
    from anchortools.dataset.torch_dataset import AnchorDataset

    ds = AnchorDataset(built["root"] / "ds", "val")
    assert len(ds) == built["info"]["splits"]["val"]["rows"]
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))
    assert batch["trajectory"].shape == (4, 10, 2) and batch["anchor_id"].dtype == torch.int64
    assert len(batch["prompt"]) == 4
    np.testing.assert_allclose(
        batch["trajectory"][0].numpy(), np.asarray(built["rows"]["val"][0]["trajectory"]), atol=0
    )


def test_carla_frame_export_mirrors_y_and_nothing_else(built: dict, tmp_path: Path) -> None:
    """DESIGN: internal data is REP-103; an export flag gives SimLingo's/CARLA's y-right rows."""
    root = built["root"]
    info = make_dataset(
        root / "samples",
        root / "cb",
        tmp_path / "carla",
        logs_dir=root / "logs",
        seed=3,
        frame="carla",
    )
    assert info["frame"] == "carla" and built["info"]["frame"] == "rep103"
    rep = {r["sample_id"]: r for r in _all(built)}
    carla = [
        r
        for s in ("train", "val", "test")
        for r in pq.read_table(tmp_path / "carla" / s).to_pylist()
    ]
    assert len(carla) == len(rep)
    feats = list(built["info"]["agent_features"])
    flip_agent = np.array([-1.0 if f in ("y", "heading", "vy") else 1.0 for f in feats])
    for r in carla:
        a = rep[r["sample_id"]]
        for col in (
            "trajectory",
            "expert_future",
            "history",
            "path",
            "target_point",
            "target_point_next",
        ):
            v, w = np.asarray(r[col]).reshape(-1, 2), np.asarray(a[col]).reshape(-1, 2)
            np.testing.assert_allclose(v, w * [1.0, -1.0], atol=1e-6)
        if a["dream_trajectory"] is None:
            assert r["dream_trajectory"] is None
        ag_c = np.asarray(r["agents"]).reshape(-1, len(feats))
        ag_r = np.asarray(a["agents"]).reshape(-1, len(feats))
        np.testing.assert_allclose(ag_c, ag_r * flip_agent, atol=1e-6)
        for col in (
            "anchor_id",
            "topn_ids",
            "topn_weights",
            "prompt",
            "answer",
            "kind",
            "agents_mask",
        ):
            assert r[col] == a[col], col


def test_the_dataset_carries_its_codebook(built: dict, tmp_path: Path) -> None:
    """``DATASET/codebook/`` is the codebook the rows were labelled with, so training reads
    nothing else; a dataset without it asks for ``--codebook``."""
    import shutil

    from anchortools.anchors.codebook import load_codebook
    from anchortools.errors import InputError
    from anchortools.train.inputs import read_inputs

    ds = built["root"] / "ds"
    own = load_codebook(ds / "codebook")
    info = json.loads((ds / "info.json").read_text())
    assert own.sha256 == info["codebook"]["sha256"]
    mine, given = read_inputs(ds), read_inputs(ds, built["root"] / "cb")
    np.testing.assert_array_equal(mine.anchors, given.anchors)
    assert mine.codebook_dir == (ds / "codebook").absolute()
    bare = tmp_path / "ds"
    shutil.copytree(ds, bare)
    shutil.rmtree(bare / "codebook")
    with pytest.raises(InputError, match="--codebook"):
        read_inputs(bare)
    np.save(bare / "anchors.npy", own.anchors)  # (a stray file does not count)
    shutil.copytree(ds / "codebook", bare / "codebook")
    (bare / "codebook" / "anchors.npy").write_bytes(b"damaged")
    with pytest.raises(InputError, match=r"anchors\.npy"):
        read_inputs(bare)


def test_the_dataset_opens_in_hugging_face_datasets(built: dict, tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """Every column loads in ``datasets``; nulls only in NULLABLE_COLUMNS; the documented
    MODEL_COLUMNS recipe batches with PyTorch's default collate, equal to the Parquet rows."""
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    import datasets
    from torch.utils.data import DataLoader

    from anchortools.dataset.build import MODEL_COLUMNS, NULLABLE_COLUMNS

    files = str(built["root"] / "ds" / "train" / "*.parquet")
    ds = datasets.load_dataset("parquet", data_files={"train": files}, split="train",
                               cache_dir=str(tmp_path / "hf"))
    rows = built["rows"]["train"]
    assert len(ds) == len(rows) and set(ds.column_names) == set(rows[0])
    with_null = {k for r in rows for k, v in r.items() if v is None}
    assert with_null and with_null <= set(NULLABLE_COLUMNS)
    assert not with_null & set(MODEL_COLUMNS)
    loader = DataLoader(ds.select_columns(list(MODEL_COLUMNS)).with_format("torch"),
                        batch_size=16)
    batch = next(iter(loader))
    np.testing.assert_allclose(batch["trajectory"].numpy(),
                               np.asarray([r["trajectory"] for r in rows[:16]], np.float32))
    assert batch["agents_mask"].dtype.is_floating_point is False
    # the trajectories load as nested (T, 2) lists, batched to (B, T, 2); points as [2]
    spec = built["info"]["spec"]
    for name, points in (("trajectory", spec["steps"]), ("expert_future", spec["steps"]),
                         ("dream_trajectory", spec["steps"]),
                         ("history", spec["history_steps"]), ("path", spec["path_points"])):
        assert ds.features[name] == datasets.List(
            datasets.List(datasets.Value("float32"), length=2), length=points), name
    assert ds.features["target_point"] == datasets.List(datasets.Value("float32"), length=2)
    assert tuple(batch["trajectory"].shape) == (16, spec["steps"], 2)
    assert tuple(batch["history"].shape) == (16, spec["history_steps"], 2)
    assert tuple(batch["target_point"].shape) == (16, 2)


def test_geometry_columns_say_their_unit_frame_and_shape(built: dict, tmp_path: Path) -> None:
    """Every ego-frame point column of the sample store and of the dataset carries Parquet
    field metadata: metres, the frame it is in (REP-103, or CARLA for a --frame carla export)
    and its (points, 2) shape — checked against the rows' own lengths; the codebook states its
    frame too."""
    root = built["root"]
    ds_schema = pq.read_schema(next((root / "ds" / "train").glob("*.parquet")))
    samples = pq.read_schema(next((root / "samples").rglob("*.parquet")))
    row = built["rows"]["train"][0]
    geometry = ("trajectory", "expert_future", "dream_trajectory", "target_point",
                "target_point_next", "history", "path")
    spec = built["info"]["spec"]
    points = {"trajectory": spec["steps"], "expert_future": spec["steps"],
              "dream_trajectory": spec["steps"], "history": spec["history_steps"],
              "path": spec["path_points"]}
    for name in geometry:
        meta = {k.decode(): v.decode() for k, v in ds_schema.field(name).metadata.items()}
        assert meta["unit"] == "m" and meta["frame"].startswith("ego at t0, ROS REP-103")
        shape = json.loads(meta["shape"])
        # the trajectories nested (points, 2), the target points one [x, y]
        assert shape == ([points[name], 2] if name in points else [2]), (name, shape)
        typ = ds_schema.field(name).type
        assert (typ.list_size, *([typ.value_type.list_size] if len(shape) == 2 else [])) \
            == tuple(shape), (name, typ)
        if row[name] is not None:
            assert np.asarray(row[name]).shape == tuple(shape)
    for name in ("future", "history", "path", "target_point"):
        meta = samples.field(name).metadata
        assert meta[b"unit"] == b"m" and b"REP-103" in meta[b"frame"]
    assert json.loads(samples.field("future").metadata[b"shape"]) == [spec["steps"], 2]
    cb = json.loads((root / "ds" / "codebook" / "codebook.json").read_text())
    assert (cb["frame"], cb["units"]) == ("rep103", "m")
    make_dataset(root / "samples", root / "cb", tmp_path / "carla", logs_dir=root / "logs",
                 seed=3, frame="carla")
    carla = pq.read_schema(next((tmp_path / "carla" / "train").glob("*.parquet")))
    assert carla.field("trajectory").metadata[b"frame"] == b"ego at t0, CARLA: x forward, y right"
    assert "agents" not in {f.name for f in ds_schema if f.metadata}  # not a point column
