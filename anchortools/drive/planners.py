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
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from anchortools.errors import InputError
from anchortools.provenance import log_store_sources, read_json_or_none

if TYPE_CHECKING:
    from anchortools.images import ImageSpec
    from anchortools.sim.camera import CameraSpec

__all__ = [
    "REFERENCES",
    "DriverSpec",
    "RunPlanner",
    "check_run_spec",
    "install_driver",
    "load_planner",
    "run_spec",
    "training_camera",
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


def _training_sim_logs(run_dir: str | Path
                       ) -> tuple[list[tuple[dict[str, Any], list[dict[str, Any]]]] | None, str]:
    """The ``sim_logs`` manifests the run's dataset was made from, each with the episodes of it
    that were ingested: ``(manifests, how)``.

    Follows run -> dataset -> sample store / log store -> each ingested file's folder
    ``manifest.json`` of kind ``sim_logs`` (its ``episodes[].file``). ``manifests`` is None
    when the chain cannot be followed (``how`` says where it broke); ``how`` otherwise counts
    the ingested inputs.
    """
    d = _dataset_dir(Path(run_dir))
    dm = read_json_or_none(d / "manifest.json") or {}
    inputs = dm.get("inputs") or {}
    log_dirs: list[Path] = []
    if (inputs.get("logs") or {}).get("path"):
        log_dirs.append(Path(inputs["logs"]["path"]))
    sp = (inputs.get("samples") or {}).get("path")
    if sp:
        sm = read_json_or_none(Path(sp) / "manifest.json") or {}
        ld = (sm.get("inputs") or {}).get("logs_dir")
        if ld:
            log_dirs.append(Path(ld))
    if not log_dirs:
        return None, f"{d / 'manifest.json'} names no log store"
    sources, how = log_store_sources(log_dirs)
    if sources is None:
        return None, how
    return [(src.manifest, src.episodes) for src in sources if src.manifest is not None], how


def training_seeds(run_dir: str | Path) -> tuple[set[int] | None, str]:
    """Seeds of the simulated episodes the run's dataset was made from.

    Follows run -> dataset -> sample store / log store -> each ingested file's folder
    ``manifest.json`` of kind ``sim_logs`` (its ``episodes[].file`` and ``seed``). Returns
    ``(seeds, how)``; ``seeds`` is None when the chain cannot be followed (``how`` says where
    it broke), an empty set when the data was not simulated.
    """
    sims, how = _training_sim_logs(run_dir)
    if sims is None:
        return None, how
    seeds = {int(ep["seed"]) for _sim, eps in sims for ep in eps}
    return seeds, f"{len(seeds)} simulated episode seed(s) from {how}"


#: The camera rate ``simulate`` logs at unless told otherwise (Hz).
DEFAULT_CAMERA_HZ = 2.0


def training_camera(run_dir: str | Path) -> tuple[CameraSpec | None, float, str]:
    """The simulated camera the run's dataset frames were rendered with: ``(spec, hz, how)``.

    Read from the ``sim_logs`` manifests of the run's data (:func:`training_seeds`' chain):
    ``parameters.camera_spec`` (with its rate), or, for logs written before the spec was
    recorded, highway-env's world view. ``spec`` is None when the chain cannot be followed or
    no ingested episode logged a camera (``how`` says which).

    Raises:
        InputError: the ingested episodes were logged with different cameras.
    """
    from anchortools.sim.camera import CameraSpec

    sims, how = _training_sim_logs(run_dir)
    if sims is None:
        return None, DEFAULT_CAMERA_HZ, how
    found: set[tuple[CameraSpec, float]] = set()
    for sim, eps in sims:
        params = sim.get("parameters") or {}
        for ep in eps:
            if not ep.get("camera"):
                continue
            rec = params.get("camera_spec")
            if rec:
                cam = CameraSpec.from_dict(rec)
                hz = float(rec.get("hz", ep.get("camera_hz", DEFAULT_CAMERA_HZ)))
            else:
                cam = CameraSpec(view=str(ep.get("camera_view", "world")))
                hz = float(ep.get("camera_hz", DEFAULT_CAMERA_HZ))
            found.add((cam, hz))
    if not found:
        return None, DEFAULT_CAMERA_HZ, f"no camera in the simulated logs of {how}"
    if len(found) > 1:
        raise InputError(Path(run_dir), f"the run's data was logged with {len(found)} different "
                                        "cameras: drive cannot render its live frame")
    cam, hz = found.pop()
    return cam, hz, f"the simulated logs' camera ({how})"


@functools.lru_cache(maxsize=4)
def _load(run_dir: str, device: str) -> tuple[Any, Any, dict[str, Any]]:
    import torch

    from anchortools.model.run import load_run

    torch.set_num_threads(1)
    trained = load_run(run_dir, torch.device(device))
    spec, info = run_spec(run_dir)
    return trained, spec, info


def run_vision(trained: Any) -> str:
    """The run's ``vision`` (``none``, ``patch``, ``hf``): whether its model reads camera
    frames (``none`` for a config without the field)."""
    cfg = getattr(trained, "model_config", None)
    if cfg is None:
        cfg = getattr(getattr(trained, "model", None), "config", None)
    vision = getattr(cfg, "vision", None)
    vision = getattr(vision, "value", vision)  # a str enum gives its value
    return str(vision or "none")


class RunPlanner:
    """A trained run as a planner: one input row -> the plan (REP-103 ego frame).

    A run whose model reads images (:func:`run_vision` not ``none``) gets the live camera:
    ``image_spec`` (its dataset's ``info.json["images"]``), ``history_frames``, and the
    simulated camera its training logs were rendered with (``camera``, ``camera_hz``;
    :func:`training_camera`, the default :class:`~anchortools.sim.camera.CameraSpec` where the
    logs cannot be found, said in ``camera_how``). Its rows then carry ``image`` and
    ``image_valid`` (:class:`~anchortools.drive.inputs.LiveFrames`).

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
        self.vision = run_vision(self.trained)
        self.image_spec: ImageSpec | None = None
        self.history_frames = 0
        self.camera: CameraSpec | None = None
        self.camera_hz = DEFAULT_CAMERA_HZ
        self.camera_how = ""
        if self.vision != "none":
            from anchortools.images import ImageSpec
            from anchortools.sim.camera import CameraSpec

            images = self.info.get("images")
            if not images:
                raise InputError(Path(run_dir), f"the run's model reads images (vision "
                                                f"{self.vision!r}) but its dataset has none")
            self.image_spec = ImageSpec.from_dict(images)
            self.history_frames = int(images.get("history_frames") or 0)
            cam, self.camera_hz, how = training_camera(run_dir)
            self.camera = cam if cam is not None else CameraSpec()
            self.camera_how = how if cam is not None else f"the default camera ({how})"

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
        if self.image_spec is not None:
            if r.image is None or r.image_valid is None:
                raise ValueError("a vision run's row needs its camera frames (image)")
            batch["image"] = torch.as_tensor(r.image, dtype=torch.uint8)[None]  # (1, F, 3, H, W)
            batch["image_valid"] = torch.as_tensor(r.image_valid, dtype=torch.bool)[None]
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
