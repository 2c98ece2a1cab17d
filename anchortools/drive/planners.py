"""The drivers of ``drive``: three reference drivers and a trained run.

* ``expert`` - the driver that made the simulated logs (:class:`anchortools.sim.expert.
  ExpertVehicle`: IDM + MOBIL + predictive yielding);
* ``idm`` - highway-env's own :class:`~highway_env.vehicle.behavior.IDMVehicle` (IDM + MOBIL);
* ``constant-velocity`` - keeps its start speed and its lane (and the route's lanes at a
  junction); brakes for nothing;
* ``run`` - a trained AnchorVLA run: its plan is tracked by :mod:`anchortools.drive.controller`.

Every driver starts from the same scene (:func:`anchortools.sim.scenarios.build_scene` with the
episode's seed), so every driver meets the same traffic. The scene's per-second hooks hold the
ego object itself, so a driver other than the scene's own is installed by changing the ego's
class in place (a subclass of the scene's :class:`ExpertVehicle`; state, lane and route stay).

Importing this module does not import highway-env or torch; :func:`install_driver` and
:class:`RunPlanner` do.
"""

from __future__ import annotations

import functools
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from anchortools.errors import InputError

__all__ = [
    "REFERENCES",
    "DriverSpec",
    "RunPlanner",
    "check_run_spec",
    "install_driver",
    "load_planner",
    "run_spec",
    "training_seeds",
]

#: Reference drivers (``--planner``); ``run`` drives the RUN folders.
REFERENCES = ("expert", "idm", "constant-velocity")


@dataclass(frozen=True)
class DriverSpec:
    """One driver of a report: a reference (``kind`` in :data:`REFERENCES`) or a run."""

    name: str
    kind: str
    run_dir: str | None = None
    flow_steps: int | None = 2
    device: str = "cpu"


def _ego_classes() -> dict[str, type]:
    from highway_env.vehicle.kinematics import Vehicle

    from anchortools.sim.expert import ExpertVehicle

    class ConstantVelocityEgo(ExpertVehicle):
        """Lane keeping at constant speed (highway-env's lane controller, no acceleration)."""

        def act(self, action: Any = None) -> None:
            if self.crashed:
                return
            self.follow_road()
            steer = float(np.clip(self.steering_control(self.target_lane_index),
                                  -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))
            Vehicle.act(self, {"steering": steer, "acceleration": 0.0})

    class PlanFollowingEgo(ExpertVehicle):
        """Applies the controller's command (``self.command``: highway-env's steering, y down,
        and acceleration); keeps the expert's no-reverse and no-push stepping."""

        command: dict[str, float]

        def act(self, action: Any = None) -> None:
            if self.crashed:
                return
            Vehicle.act(self, dict(self.command))

    return {"constant-velocity": ConstantVelocityEgo, "run": PlanFollowingEgo}


@functools.cache
def _classes() -> dict[str, type]:
    return _ego_classes()


def install_driver(scene: Any, kind: str) -> None:
    """Make the scene's ego (built with driver ``expert``) drive as ``kind`` (in place)."""
    if kind in ("expert", "idm"):
        return
    cls = _classes()[kind]
    scene.ego.__class__ = cls
    if kind == "run":
        scene.ego.command = {"steering": 0.0, "acceleration": 0.0}


# -- runs ---------------------------------------------------------------------------------------


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _dataset_dir(run_dir: Path) -> Path:
    from anchortools.store import read_manifest

    manifest = read_manifest(run_dir, kind="run")
    path = ((manifest.get("inputs") or {}).get("dataset") or {}).get("path")
    if not path:
        raise InputError(run_dir / "manifest.json", "run manifest names no dataset")
    d = Path(path)
    if not (d / "info.json").is_file():
        raise InputError(run_dir, f"the run's dataset {d} is missing (its trajectory spec and "
                                  "agents are needed to build the model's inputs)")
    return d


def run_spec(run_dir: str | Path) -> tuple[Any, dict[str, Any]]:
    """``(TrajectorySpec, dataset info)`` of a run (its dataset's samples spec)."""
    from anchortools.dataset.reader import read_info
    from anchortools.normalize.spec import TrajectorySpec

    d = _dataset_dir(Path(run_dir))
    info = read_info(d)
    raw = dict(info["spec"])
    known = set(TrajectorySpec.__dataclass_fields__)
    try:
        spec = TrajectorySpec(**{k: v for k, v in raw.items() if k in known})
    except (TypeError, ValueError) as err:
        raise InputError(d / "info.json", f"bad trajectory spec: {err}") from None
    return spec, info


def training_seeds(run_dir: str | Path) -> tuple[set[int] | None, str]:
    """Seeds of the simulated episodes the run's dataset was made from.

    Follows run -> dataset -> sample store / log store -> each ingested file's folder
    ``manifest.json`` of kind ``sim_logs`` (its ``episodes[].file`` and ``seed``). Returns
    ``(seeds, how)``; ``seeds`` is None when the chain cannot be followed (``how`` says where
    it broke), an empty set when the data was not simulated.
    """
    d = _dataset_dir(Path(run_dir))
    dm = _read_json(d / "manifest.json") or {}
    inputs = dm.get("inputs") or {}
    log_dirs: list[Path] = []
    if (inputs.get("logs") or {}).get("path"):
        log_dirs.append(Path(inputs["logs"]["path"]))
    sp = (inputs.get("samples") or {}).get("path")
    if sp:
        sm = _read_json(Path(sp) / "manifest.json") or {}
        ld = (sm.get("inputs") or {}).get("logs_dir")
        if ld:
            log_dirs.append(Path(ld))
    if not log_dirs:
        return None, f"{d / 'manifest.json'} names no log store"
    seeds: set[int] = set()
    files: set[Path] = set()
    for ld in dict.fromkeys(log_dirs):
        lm = _read_json(ld / "manifest.json")
        if lm is None:
            return None, f"log store {ld} is missing"
        for rec in lm.get("inputs") or []:
            if isinstance(rec, dict) and rec.get("path"):
                files.add(Path(rec["path"]))
    missing = sorted(str(f) for f in files if not f.exists())
    if missing:  # e.g. paths recorded relative to another working directory
        return None, (f"{len(missing)} of the log store's {len(files)} inputs are not found "
                      f"from here (e.g. {missing[0]})")
    sim_dirs = {f.parent for f in files} | {f for f in files if f.is_dir()}
    for sd in sim_dirs:
        sim = _read_json(sd / "manifest.json")
        if not sim or sim.get("kind") != "sim_logs":
            continue
        names = {f.name for f in files}
        for ep in sim.get("episodes") or []:
            if ep.get("file") in names or sd in files:
                seeds.add(int(ep["seed"]))
    return seeds, f"{len(seeds)} simulated episode seed(s) from {len(files)} ingested input(s)"


@functools.lru_cache(maxsize=4)
def _load(run_dir: str, device: str) -> tuple[Any, Any, dict[str, Any]]:
    import torch

    from anchortools.model.run import load_run

    torch.set_num_threads(1)
    trained = load_run(run_dir, torch.device(device))
    spec, info = run_spec(run_dir)
    return trained, spec, info


class RunPlanner:
    """A trained run as a planner: one input row -> the plan (REP-103 ego frame).

    Args:
        run_dir: the run folder.
        flow_steps: Euler steps of the flow decoder.
        device: torch device.
        seed: the flow's noise generator seed (same seed, same plans).
    """

    def __init__(self, run_dir: str, flow_steps: int | None = 2, device: str = "cpu",
                 seed: int = 0) -> None:
        import torch

        self.trained, self.spec, self.info = _load(str(run_dir), device)
        self.frame = str(self.info.get("frame", "rep103"))
        self.max_agents = int(self.info["max_agents"])
        self.flow_steps = flow_steps
        self.device = torch.device(device)
        self.generator = torch.Generator(device=self.device).manual_seed(int(seed) % 2**63)
        anchors = np.asarray(self.trained.anchors, np.float64)
        from anchortools.dataset.frames import points_to_frame

        self.anchors_rep103 = points_to_frame(anchors, self.frame)  # the codebook is REP-103

    def plan(self, row: Any) -> dict[str, Any]:
        """``{"trajectory" (T, 2), "candidates" (M, T, 2), "anchor_ids" (M,), "chosen_anchor",
        "model_s"}`` for one :class:`~anchortools.drive.inputs.Row` (REP-103 out)."""
        import torch

        from anchortools.dataset.frames import points_to_frame

        r = row.in_frame(self.frame)

        def t(a: Any, dtype: Any = torch.float32) -> Any:
            return torch.as_tensor(np.asarray(a), dtype=dtype)[None]

        batch = {
            "history": t(r.history), "target_point": t(r.target_point),
            "target_point_next": t(r.target_point_next),
            "speed": torch.tensor([r.speed], dtype=torch.float32),
            "agents": t(r.agents), "agents_mask": t(r.agents_mask, torch.bool),
            "command": torch.tensor([r.command], dtype=torch.long),
            "prompt": [r.prompt], "kind": ["driving"],
        }
        t0 = time.perf_counter()
        pred = self.trained.model.predict(self.trained.processor(batch), flow_steps=self.flow_steps,
                                          generator=self.generator)
        model_s = time.perf_counter() - t0
        traj = pred.trajectory[0].detach().float().cpu().numpy()
        cands = pred.candidates[0].detach().float().cpu().numpy()
        ids = pred.topm_ids[0].detach().cpu().numpy().astype(int)
        chosen = int(pred.chosen[0])
        return {
            "trajectory": points_to_frame(traj, self.frame),
            "candidates": points_to_frame(cands, self.frame),
            "anchor_ids": ids,
            "chosen_anchor": int(ids[chosen]),
            "anchor": self.anchors_rep103[int(ids[chosen])],
            "model_s": model_s,
        }


def load_planner(driver: DriverSpec, seed: int) -> RunPlanner | None:
    """The planner object of a ``run`` driver (None for the references)."""
    if driver.kind != "run":
        return None
    assert driver.run_dir is not None
    return RunPlanner(driver.run_dir, driver.flow_steps, driver.device, seed)


def check_run_spec(run_dir: str | Path, sim_hz: int, min_horizon_s: float = 1.0) -> Any:
    """The run's trajectory spec, checked against the simulator's rate.

    Raises:
        InputError: ``dt`` is not a whole number of simulator steps, or the plan is shorter
            than ``min_horizon_s`` (the controller's speed horizon).
    """
    spec, _info = run_spec(run_dir)
    steps_per_wp = spec.dt * sim_hz
    if abs(steps_per_wp - round(steps_per_wp)) > 1e-6 or round(steps_per_wp) < 1:
        raise InputError(run_dir, f"trajectory spec dt={spec.dt} s is not a whole number of "
                                  f"simulator steps (1/{sim_hz} s): the waypoints would fall "
                                  "between simulated states")
    if spec.steps * spec.dt < min_horizon_s - 1e-9:
        raise InputError(run_dir, f"trajectory spec T={spec.steps} x dt={spec.dt} s covers "
                                  f"{spec.steps * spec.dt:.2f} s, less than the controller's "
                                  f"{min_horizon_s:.1f} s speed horizon")
    return spec
