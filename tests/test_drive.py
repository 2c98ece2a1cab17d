"""``drive`` in the simulator: scored episodes, the live inputs against the offline stages, a
tiny trained run end to end, and the one-line errors."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from anchortools.cli.main import app
from anchortools.drive.episode import Task, drive_episode, plan_drive_episodes
from anchortools.drive.planners import DriverSpec
from anchortools.errors import InputError
from anchortools.schema import FORMAT_VERSION

pytest.importorskip("highway_env", reason="the sim extra (highway-env) is not installed")
torch = pytest.importorskip("torch", reason="the train extra (torch) is not installed")
runner = CliRunner()
SCHEMA = Path(__file__).resolve().parents[1] / "schemas" / "drive_metrics.schema.json"


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny run trained for one epoch per stage on synthetic driving rows (SimLingo spec)."""
    from anchortools.dataset.build import make_dataset
    from anchortools.testing.stores import write_synthetic_codebook, write_synthetic_stores
    from anchortools.train.config import TrainConfig
    from anchortools.train.loop import train

    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("drive_run")
    write_synthetic_stores(root, n_logs=2, duration_s=10.0, sample_every=8, seed=1)
    write_synthetic_codebook(root / "cb", k=16)
    make_dataset(root / "samples", root / "cb", root / "ds", logs_dir=root / "logs", seed=0,
                 mix="driving=1")
    cfg = TrainConfig(stage1_epochs=1, stage2_epochs=1, batch_size=16, lr=3e-3,
                      model={"hidden": 16, "layers": 1, "heads": 2, "darf_layers": 1,
                             "top_m": 3, "max_prompt_tokens": 48})
    train(root / "ds", root / "cb", root / "run", cfg, progress=False)
    return root / "run"


def _episode(scenario: str) -> object:
    return next(e for e in plan_drive_episodes("all", 4, 1000) if e.scenario == scenario)


def _lone_highway(monkeypatch: pytest.MonkeyPatch, obstacle_ahead: float | None) -> dict:
    """Patch the highway scene: no traffic, optionally a stopped car ``obstacle_ahead`` m ahead
    of the ego in its lane. Returns facts of the built scene."""
    from highway_env.vehicle.kinematics import Vehicle

    import anchortools.sim.scenarios as S

    real = S.build_scene
    facts: dict = {}

    def build(name, seed, driver="expert", render=False, **kw):
        scene = real(name, seed, driver, render, **kw)
        ego, road = scene.ego, scene.road
        road.vehicles = [ego]
        scene.tick = None
        facts.update(speed=float(ego.speed), length=float(ego.LENGTH))
        if obstacle_ahead is not None:
            lane = road.network.get_lane(ego.lane_index)
            s = lane.local_coordinates(ego.position)[0] + obstacle_ahead
            car = Vehicle(road, lane.position(s, 0.0), lane.heading_at(s), 0.0)
            car.anchor_category = "car"
            road.vehicles.append(car)
            facts["obstacle_length"] = float(car.LENGTH)
        return scene

    monkeypatch.setattr(S, "build_scene", build)
    return facts


def test_scripted_collision_is_counted_once(monkeypatch):
    facts = _lone_highway(monkeypatch, obstacle_ahead=80.0)
    ep = _episode("highway")
    r = drive_episode(Task(DriverSpec("constant-velocity", "constant-velocity"), ep))
    assert r["infractions"] == ["collision_vehicle"]
    assert r["end"] == "collision" and r["penalty"] == pytest.approx(0.6)
    # the boxes meet when the centres are one car length apart (at 20 Hz, within one step)
    contact = 80.0 - 0.5 * (facts["length"] + facts["obstacle_length"])
    assert r["rc"] * r["route_m"] == pytest.approx(contact, abs=facts["speed"] / 20 + 0.1)
    assert r["ds"] == pytest.approx(0.6 * r["rc"])
    assert not r["success"]


def test_route_completion_of_a_timed_out_route(monkeypatch):
    facts = _lone_highway(monkeypatch, obstacle_ahead=None)
    ep = _episode("highway")
    r = drive_episode(Task(DriverSpec("constant-velocity", "constant-velocity"), ep,
                           time_limit_s=4.0))
    assert r["infractions"] == ["scenario_timeout"]
    # constant speed on a straight lane for 4 s: 4 v metres of the route
    assert r["rc"] == pytest.approx(4.0 * facts["speed"] / r["route_m"], rel=1e-3)
    assert r["ds"] == pytest.approx(0.7 * r["rc"])
    assert r["efficiency"] is None  # no traffic around: nothing to compare with
    assert r["comfort"] == 1.0


def _route_xy(path: Path) -> np.ndarray:
    from mcap_ros2.reader import read_ros2_messages

    msg = next(m.ros_msg for m in read_ros2_messages(str(path), topics=["/route"]))
    return np.array([(p.pose.position.x, p.pose.position.y) for p in msg.poses])


def test_episodes_drive_the_route_simulate_publishes(tmp_path):
    """Episode i of a seed is simulate's episode i (seed, variant) and drives the /route that
    simulate logs for it; the route is scored up to the catalogue's goal."""
    from anchortools.sim import catalog
    from anchortools.sim.pipeline import plan_episodes, simulate_episode

    eps = plan_drive_episodes("all", 12, 1000)
    specs = plan_episodes("all", 12, 1000, duration=10.0)
    assert [(e.scenario, e.seed, e.variant) for e in eps] == \
        [(s.scenario, s.seed, s.variant) for s in specs]
    ep, spec = eps[11], specs[11]
    assert ep.scenario == "roundabout" and ep.variant == 1
    assert (ep.route_m, ep.time_limit_s, ep.ability) == (
        catalog.GOAL_M["roundabout"], catalog.TIME_LIMIT_S["roundabout"],
        catalog.ABILITY["roundabout"])
    (tmp_path / "d").mkdir()
    (tmp_path / "s").mkdir()
    r = drive_episode(Task(DriverSpec("expert", "expert"), ep, record_dir=str(tmp_path / "d"),
                           time_limit_s=1.0))
    simulate_episode(spec, tmp_path / "s")
    driven = _route_xy(tmp_path / "d" / r["record"])
    # 10 s x 40 m: past the roundabout's exit (where the variants differ)
    logged = _route_xy(tmp_path / "s" / spec.file)
    assert 10 < len(logged) <= len(driven)
    assert np.hypot(*np.diff(logged, axis=0).T).sum() > catalog.GOAL_M["roundabout"] - 5.0
    assert np.abs(driven[:len(logged)] - logged).max() < 1e-9
    seg = np.hypot(*np.diff(driven, axis=0).T)
    goal = int(np.searchsorted(np.cumsum(seg), catalog.GOAL_M["roundabout"] + 1e-6)) + 1
    assert r["route_m"] == pytest.approx(float(seg[:goal - 1].sum()), abs=0.01)


def test_live_inputs_equal_the_offline_rows(tmp_path):
    """Record an episode, build its rows offline with the real stages (ingest -> normalize,
    which reads the log's route -> make-dataset), replay the same episode through the live
    path: the inputs agree at every offline t0."""
    from anchortools.dataset import prompts as P
    from anchortools.dataset.build import make_dataset
    from anchortools.ingest.pipeline import ingest
    from anchortools.normalize.pipeline import normalize
    from anchortools.normalize.spec import TrajectorySpec
    from anchortools.testing.stores import write_synthetic_codebook

    spec = TrajectorySpec()
    ep = _episode("roundabout")
    r = drive_episode(Task(DriverSpec("expert", "expert"), ep, record_dir=str(tmp_path),
                           probe_spec=spec, probe_agents=16, time_limit_s=8.0))
    logs, samples, ds = tmp_path / "logs", tmp_path / "samples", tmp_path / "ds"
    ingest([tmp_path / r["record"]], logs, progress=False)
    assert list((logs / "routes").glob("log_id=*"))  # the recorded /route reached the store
    normalize(logs, samples, spec, progress=False)
    write_synthetic_codebook(tmp_path / "cb", steps=spec.steps, dt=spec.dt, k=16)
    make_dataset(samples, tmp_path / "cb", ds, logs_dir=logs, mix="driving=1", max_agents=16)
    sample_rows = pq.read_table(next((samples / "samples").rglob("*.parquet")))
    rows = pa.concat_tables([pq.read_table(f) for f in sorted(ds.rglob("part-*.parquet"))])
    assert rows.num_rows == sample_rows.num_rows >= 8
    assert set(sample_rows.column("nav_source").to_pylist()) == {"route"}
    assert set(rows.column("nav_source").to_pylist()) == {"route"}
    assert set(rows.column("kind").to_pylist()) == {"driving"}
    live = {row.t0_ns: row for row in r["rows"]}

    def vec(name: str, i: int) -> np.ndarray:
        return np.asarray(rows.column(name)[i].as_py(), np.float64)

    n_agents = n_commands = 0
    for i, t in enumerate(rows.column("t0_ns").to_pylist()):
        row = live[t]
        # float32 storage of the offline rows: 1e-5 m is ~100 float32 ulps at 1 km
        assert np.abs(vec("history", i).reshape(-1, 2) - row.history).max() <= 1e-5
        assert np.abs(vec("target_point", i) - row.target_point).max() <= 1e-5
        assert np.abs(vec("target_point_next", i) - row.target_point_next).max() <= 1e-5
        assert rows.column("command")[i].as_py() == row.command
        assert rows.column("speed")[i].as_py() == pytest.approx(row.speed, abs=1e-6)
        agents = vec("agents", i).reshape(16, -1)
        mask = np.asarray(rows.column("agents_mask")[i].as_py())
        assert (mask == row.agents_mask).all()
        m = row.agents_mask
        n_agents += int(m.sum())
        # position, heading, size, category: equal; velocity: offline central vs live backward
        # differences of 10 Hz detections (within what a 10 Hz step of IDM traffic changes)
        pos = [0, 1, 2, 5, 6, 7]
        if m.any():
            assert np.abs(agents[m][:, pos] - row.agents[m][:, pos]).max() <= 1e-5
            # an agent's first detection has no backward difference (live: 0); offline has one
            seen = m & (np.abs(row.agents[:, 3:5]).sum(1) > 0)
            if seen.any():
                assert np.abs(agents[seen][:, 3:5] - row.agents[seen][:, 3:5]).max() < 2.0
        # make-dataset words half its prompts as a command sentence: the live row's values
        # give the same prompt in that form too
        prompt = rows.column("prompt")[i].as_py()
        use_command = P.TARGET_POINT_TOKEN not in prompt
        n_commands += use_command
        if use_command:
            assert prompt == P.driving_prompt(row.speed, row.command, row.target_point, True)
        else:
            assert prompt == row.prompt
    assert n_agents > 0
    assert 0 < n_commands < rows.num_rows


def _strip_timings(m: dict) -> dict:
    m = json.loads(json.dumps(m))
    m.pop("wall_s", None)
    for d in m["drivers"].values():
        d.pop("speed")
        for lat in d["latency"].values():
            lat.pop("median_s")
            lat.pop("p95_s")
    return m


def test_same_seed_same_metrics(tiny_run, tmp_path):
    from anchortools.drive.pipeline import drive

    kw = dict(episodes=1, scenario="merge", time_limit_s=3.0, progress=False)
    drive([tiny_run], tmp_path / "a", **kw)
    drive([tiny_run], tmp_path / "b", **kw)
    a = json.loads((tmp_path / "a" / "metrics.json").read_text())
    b = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert _strip_timings(a) == _strip_timings(b)
    cols = ["driver", "rc", "ds", "infractions", "efficiency", "comfort", "steps"]
    ta = pq.read_table(tmp_path / "a" / "episodes.parquet", columns=cols)
    tb = pq.read_table(tmp_path / "b" / "episodes.parquet", columns=cols)
    assert ta.equals(tb)
    # another seed, other episodes
    drive([tiny_run], tmp_path / "c", **{**kw, "seed": 7})
    c = json.loads((tmp_path / "c" / "metrics.json").read_text())
    assert c["seeds"] != a["seeds"]


def test_tiny_run_drives_end_to_end(tiny_run, tmp_path):
    import jsonschema
    from mcap_ros2.reader import read_ros2_messages

    from anchortools.ingest.pipeline import ingest

    out = tmp_path / "report"
    res = runner.invoke(app, ["drive", str(tiny_run), "-o", str(out), "--episodes", "2",
                              "--time-limit", "3", "--record", "--video", "1", "--json"])
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    jsonschema.validate(metrics, json.loads(SCHEMA.read_text()))
    assert list(metrics["drivers"]) == ["run", "expert", "constant-velocity"]
    assert metrics["held_out"]["runs"]["run"]["checked"]  # synthetic data: no sim seeds
    run = metrics["drivers"]["run"]
    assert run["episodes"] == 2
    table = pq.read_table(out / "episodes.parquet").to_pylist()
    assert len(table) == 6 and {r["seed"] for r in table} == set(metrics["seeds"])
    mine = [r for r in table if r["driver"] == "run"]
    # one plan per 0.1 s of driving (10 Hz), each timed
    assert run["latency"]["planner_step"]["n"] == sum(r["steps"] // 2 + 1 for r in mine)
    summary = (out / "summary.md").read_text()
    assert "| run |" in summary and "Give Way" in summary
    # the recorded episodes carry the plan and re-ingest as logs
    rec = out / "episodes" / mine[0]["record"]
    plans = list(read_ros2_messages(str(rec), topics=["/plan", "/plan/anchor"]))
    anchors = [m.ros_msg.data for m in plans if m.channel.topic == "/plan/anchor"]
    assert len(anchors) == mine[0]["steps"] // 2 + 1 and all(0 <= a < 16 for a in anchors)
    store = ingest([out / "episodes"], tmp_path / "logs", progress=False)
    assert store["counts"]["logs"] == 6
    assert len(list((out / "videos").iterdir())) == 3  # the first episode of every driver


def _copy_run_with_dataset(run: Path, tmp: Path, edit_info=None, dataset_manifest=None) -> Path:
    manifest = json.loads((run / "manifest.json").read_text())
    ds = Path(manifest["inputs"]["dataset"]["path"])
    new_ds, new_run = tmp / "ds", tmp / "run"
    shutil.copytree(ds, new_ds)
    shutil.copytree(run, new_run)
    if edit_info is not None:
        info = json.loads((new_ds / "info.json").read_text())
        edit_info(info)
        (new_ds / "info.json").write_text(json.dumps(info))
    if dataset_manifest is not None:
        dm = json.loads((new_ds / "manifest.json").read_text())
        dm["inputs"] = dataset_manifest
        (new_ds / "manifest.json").write_text(json.dumps(dm))
    manifest["inputs"]["dataset"]["path"] = str(new_ds)
    (new_run / "manifest.json").write_text(json.dumps(manifest))
    return new_run


def test_trajectory_spec_off_the_simulator_rate_is_one_line(tiny_run, tmp_path):
    run = _copy_run_with_dataset(tiny_run, tmp_path,
                                 edit_info=lambda i: i["spec"].update(dt=0.33))
    res = runner.invoke(app, ["drive", str(run), "-o", str(tmp_path / "r")])
    assert res.exit_code == 2
    assert len(res.stderr.strip().splitlines()) == 1 and "dt=0.33" in res.stderr
    assert not (tmp_path / "r").exists()


def test_missing_simulator_is_one_line(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "highway_env", None)
    res = runner.invoke(app, ["drive", "-o", str(tmp_path / "r")])
    assert res.exit_code == 2
    assert len(res.stderr.strip().splitlines()) == 1
    assert "pip install 'anchortools[sim]'" in res.stderr
    assert not (tmp_path / "r").exists()


def test_training_seeds_are_refused(tiny_run, tmp_path):
    from anchortools.drive.pipeline import drive

    seed0 = plan_drive_episodes("all", 2, 1000)[1].seed
    sim, logs = tmp_path / "sim", tmp_path / "logs"
    sim.mkdir()
    logs.mkdir()
    (sim / "merge_0001.mcap").write_bytes(b"")
    (sim / "manifest.json").write_text(json.dumps({
        "format_version": FORMAT_VERSION, "kind": "sim_logs",
        "episodes": [{"file": "merge_0001.mcap", "seed": seed0}, {"file": "x.mcap", "seed": 5}],
    }))
    (logs / "manifest.json").write_text(json.dumps({
        "format_version": FORMAT_VERSION, "kind": "log_store",
        "inputs": [{"path": str(sim / "merge_0001.mcap")}],
    }))
    run = _copy_run_with_dataset(tiny_run, tmp_path, dataset_manifest={"logs": {"path": str(logs)}})
    with pytest.raises(InputError, match="allow-train-seeds"):
        drive([run], tmp_path / "r", episodes=2, progress=False)
    assert not (tmp_path / "r").exists()
    m = drive([run], tmp_path / "r", episodes=2, scenario="all", allow_train_seeds=True,
              time_limit_s=1.0, progress=False)
    assert m["held_out"]["runs"]["run"]["overlap"] == [seed0]  # seed 5 is not a drive seed
    assert any("training data" in w for w in m["warnings"])
    # a log store whose inputs cannot be found from here (paths recorded relative to another
    # working directory) is not "held out": it is not checked, and the report says so
    (sim / "merge_0001.mcap").unlink()
    m = drive([run], tmp_path / "r2", episodes=2, scenario="all", time_limit_s=1.0,
              progress=False)
    assert m["held_out"]["status"] == "not checked for every run"
    assert not m["held_out"]["runs"]["run"]["checked"]
    assert any("held-out not checked" in w and "not found from here" in w
               for w in m["warnings"])
