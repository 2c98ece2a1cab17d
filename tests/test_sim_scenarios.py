"""The scenario catalogue: every scenario's ability, route, goal and time limit; the critical
events of the new scenarios; balanced variants; lane plans; what a small corpus holds."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("highway_env", reason="the sim extra (highway-env) is not installed")

from mcap.reader import make_reader

from anchortools.sim import simulate
from anchortools.sim.catalog import (
    ABILITIES,
    ABILITY,
    GOAL_M,
    PRESETS,
    SCENARIOS,
    TIME_LIMIT_S,
    VARIANTS,
)
from anchortools.sim.pipeline import plan_episodes, require_simulator, simulate_episode

NEW = ("emergency_brake", "cut_in", "overtaking", "merging", "give_way")


def _scene(name: str, seed: int, variant: int | None = None):
    require_simulator()
    from anchortools.sim.scenarios import build_scene

    return build_scene(name, seed, driver="expert", variant=variant)


def _step(scene, seconds: float, every=None) -> None:
    """Step a scene as simulate does (tick once per simulated second)."""
    for step in range(1, round(seconds * 10) + 1):
        if scene.tick is not None and (step - 1) % 10 == 0:
            scene.tick((step - 1) * 0.1)
        scene.road.act()
        scene.road.step(0.1)
        assert not scene.ego.crashed, f"{scene.name}: ego crashed at t={step / 10:.1f} s"
        if every is not None:
            every(step)


def test_catalogue_covers_every_scenario_and_ability():
    assert set(ABILITY) == set(SCENARIOS) == set(TIME_LIMIT_S) == set(GOAL_M) == set(VARIANTS)
    assert set(ABILITY.values()) <= set(ABILITIES)
    # every Bench2Drive ability has at least one scenario
    assert set(ABILITIES) - {"Normal"} <= set(ABILITY.values())
    assert ABILITY["cut_in"] == ABILITY["emergency_brake"] == "Emergency_Brake"
    from anchortools.sim import scenarios

    assert scenarios.ABILITY is ABILITY and scenarios.SCENARIOS == SCENARIOS
    docs = (Path(__file__).resolve().parents[1] / "docs" / "simulate.md").read_text()
    for name, ability in ABILITY.items():
        assert f"| `{name}` | {ability} |" in docs, name


@pytest.mark.parametrize("name", SCENARIOS)
def test_scene_has_route_goal_and_time_limit(name):
    scene = _scene(name, 11)
    info = scene.info
    assert info["ability"] == ABILITY[name] and info["time_limit_s"] == TIME_LIMIT_S[name]
    pts, heads = scene.route(GOAL_M[name])
    assert len(pts) == len(heads) > 10
    # the route starts at the ego and its goal is its last point (map frame: y flipped)
    assert np.hypot(*(pts[0] - scene.ego.position)) < 3.0
    assert info["goal"] == pytest.approx([pts[-1, 0], -pts[-1, 1]], abs=0.01)
    length = float(np.hypot(*np.diff(pts, axis=0).T).sum())
    assert info["route_length_m"] == pytest.approx(length, abs=0.2)
    assert length <= GOAL_M[name] + 3.0
    # consecutive route points are 2 m apart (no jump where a lane change is planned)
    assert np.max(np.hypot(*np.diff(pts, axis=0).T)) < 2.5


@pytest.mark.parametrize("name", NEW)
def test_new_scenarios_run_without_collision(name, tmp_path):
    for spec in plan_episodes(name, 2, 4, duration=20.0):
        entry = simulate_episode(spec, tmp_path)
        assert entry["status"] == "written", entry.get("reason")
        assert entry["ability"] == ABILITY[name]
        assert entry["distance_m"] > 50.0


def test_emergency_brake_lead_brakes_and_ego_stops_behind_it():
    scene = _scene("emergency_brake", 2)
    from anchortools.sim.actors import BrakingVehicle

    lead = next(v for v in scene.road.vehicles if isinstance(v, BrakingVehicle))
    v_ego: list[float] = []
    gaps: list[float] = []

    def watch(_step):
        v_ego.append(scene.ego.speed)
        gaps.append(float(lead.position[0] - scene.ego.position[0]))

    _step(scene, lead.brake_at + 12.0, watch)
    assert lead.event_t is not None
    k = round(lead.brake_at * 10)
    # the ego slows by more than 10 m/s after the lead's brake, and keeps a gap to it
    assert v_ego[k - 1] - min(v_ego[k:]) > 10.0
    assert min(gaps[k:]) > 0.5 * (lead.LENGTH + scene.ego.LENGTH)


def test_cut_in_changes_into_the_ego_lane_close_ahead():
    scene = _scene("cut_in", 3)
    from anchortools.sim.actors import CutInVehicle

    cutter = next(v for v in scene.road.vehicles if isinstance(v, CutInVehicle))
    seen: dict[str, float] = {}

    def watch(step):
        if cutter.event_t is not None and "gap" not in seen:
            seen["gap"] = float(cutter.position[0] - scene.ego.position[0])
            seen["t"] = step / 10
        if cutter.lane_index == scene.ego.lane_index and "v" not in seen and "t" in seen:
            seen["v"] = scene.ego.speed

    _step(scene, 25.0, watch)
    assert "t" in seen, "no cut-in"
    assert 0.0 < seen["gap"] - 0.5 * (cutter.LENGTH + scene.ego.LENGTH) <= cutter.gap + 1e-6
    assert cutter.lane_index[2] == scene.ego.lane_index[2] or scene.ego.enable_lane_change


def test_variants_come_in_equal_shares():
    specs = plan_episodes("all", 9 * 6, 0)
    turns: dict[str, list[str]] = {}
    for spec in specs:
        if spec.scenario in ("intersection", "roundabout"):
            turns.setdefault(spec.scenario, []).append(
                _scene(spec.scenario, spec.seed, spec.variant).info["manoeuvre"])
    assert sorted(turns["intersection"]) == sorted(["left", "straight", "right"] * 2)
    assert set(turns["roundabout"]) == {"right", "straight", "left", "u_turn"}
    # the variant is the episode's number within its scenario
    assert [s.variant for s in specs if s.scenario == "give_way"] == list(range(6))


def test_highway_route_follows_the_lane_plan_and_the_expert_changes_lanes():
    scene = _scene("highway", 5)
    ego = scene.ego
    plan = ego.lane_plan
    assert len(plan) >= 3
    pts, _ = scene.route(1200.0)
    y_lane = {k: scene.road.network.get_lane(("0", "1", k)).position(0.0, 0.0)[1]
              for k in range(scene.info["lanes"])}
    for (_, lane_prev), (s_at, lane) in itertools.pairwise(plan):
        if s_at > pts[-1, 0] - 5.0:
            break
        before = pts[np.argmin(np.abs(pts[:, 0] - (s_at - 40.0)))]
        after = pts[np.argmin(np.abs(pts[:, 0] - (s_at + 5.0)))]
        assert before[1] == pytest.approx(y_lane[lane_prev]) and after[1] == pytest.approx(
            y_lane[lane])
    lanes: list[int] = []
    _step(scene, 40.0, lambda _s: lanes.append(ego.lane_index[2]))
    assert np.count_nonzero(np.diff(lanes)) >= 2


def test_log_metadata_and_manifest_record_seed_scenario_ability(tmp_path):
    summary = simulate(tmp_path / "sim", "cut_in", episodes=2, seed=9, duration=3.0,
                       progress=False)
    man = json.loads((tmp_path / "sim" / "manifest.json").read_text())
    for entry, spec in zip(man["episodes"], plan_episodes("cut_in", 2, 9), strict=True):
        assert entry["seed"] == spec.seed and entry["run_seed"] == 9
        assert entry["variant"] == spec.variant and entry["ability"] == "Emergency_Brake"
    with open(tmp_path / "sim" / summary["files"][0], "rb") as fh:
        meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}["anchortools.sim"]
    assert meta["scenario"] == "cut_in" and meta["seed"] == str(man["episodes"][0]["seed"])
    assert meta["ability"] == "Emergency_Brake" and meta["run_seed"] == "9"
    assert float(meta["time_limit_s"]) == TIME_LIMIT_S["cut_in"]
    from anchortools.sim.pipeline import episode_seeds

    assert episode_seeds(man) == {e["seed"] for e in man["episodes"]}


def test_presets(tmp_path):
    from anchortools.errors import InputError

    assert PRESETS["quickstart"] == {"episodes": 48, "duration": 40.0}
    s = simulate(tmp_path / "p", "merge", episodes=1, duration=2.0, preset="ablation",
                 progress=False)
    man = json.loads((tmp_path / "p" / "manifest.json").read_text())
    assert man["parameters"]["preset"] == "ablation" and man["parameters"]["duration"] == 2.0
    assert s["counts"]["requested"] == 1
    with pytest.raises(InputError, match="unknown preset"):
        simulate(tmp_path / "q", preset="huge", progress=False)
    assert not (tmp_path / "q").exists()


def test_small_corpus_has_every_command_family(tmp_path):
    """simulate -> ingest -> normalize on one 40 s episode of each scenario: turns and lane
    changes are there, as commands and as maneuvers of the windows' futures."""
    from anchortools.ingest.pipeline import ingest
    from anchortools.normalize.pipeline import normalize
    from anchortools.sim.census import window_census

    simulate(tmp_path / "sim", "all", episodes=len(SCENARIOS), seed=0, duration=40.0,
             workers=2, progress=False)
    ingest([tmp_path / "sim"], tmp_path / "logs", progress=False)
    normalize(tmp_path / "logs", tmp_path / "samples", progress=False)
    c = window_census(tmp_path / "samples")
    cmd, man = c["commands"], c["maneuvers"]
    assert c["windows"] == sum(cmd.values()) == sum(man.values())
    assert cmd["left"] > 0 and cmd["right"] > 0
    assert cmd["lane_change_left"] + cmd["lane_change_right"] > 0
    assert man["turn_left"] > 0 and man["turn_right"] > 0
    assert man["lane_change_left"] > 0 and man["lane_change_right"] > 0
    assert man["brake"] > 0
    assert c["scenarios"].keys() <= set(SCENARIOS)


def test_an_episode_does_not_depend_on_the_episodes_before_it(tmp_path):
    """highway-env's intersection changes IDMVehicle's class attributes for every later road in
    the process; each scene starts from the defaults, so a worker's earlier episodes do not
    change a log."""
    import hashlib

    highway = plan_episodes("highway", 1, 2, duration=3.0)[0]
    crossing = plan_episodes("intersection", 1, 2, duration=1.0)[0]
    for folder in "abc":
        (tmp_path / folder).mkdir()
    simulate_episode(highway, tmp_path / "a")
    simulate_episode(crossing, tmp_path / "b")
    simulate_episode(highway, tmp_path / "c")

    def digest(folder: Path) -> str:
        return hashlib.sha256((folder / highway.file).read_bytes()).hexdigest()

    assert digest(tmp_path / "a") == digest(tmp_path / "c")
