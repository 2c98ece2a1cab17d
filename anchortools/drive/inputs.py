"""Live simulator state -> the model's input row, through the functions the offline stages use.

The live path consumes the same messages a simulated log holds (the recorder's ``/ego/odom``
and ``/perception/objects`` dicts at the log rate), decoded by ingest's own message readers, and
builds the row from them with the offline functions:

* ego history and speed: :func:`anchortools.normalize.windows.window_states` on the poses seen
  so far (the same interpolation at ``t0 - k dt``; the speed is the logged twist speed at t0);
* target points and command: the scenario's route (the one the recorder writes as ``/route``)
  through normalize's route mode, the code of every window whose ``nav_source`` is ``route``:
  :func:`anchortools.normalize.route_nav.prepare_route` once, then
  :func:`~anchortools.normalize.route_nav.route_nav_batch` on the window's pose;
* agents: :class:`anchortools.dataset.scene.LogScene` over the detections seen so far (nearest
  ``max_agents``, ego frame at t0, as ``make-dataset`` gathers them);
* the prompt of a plain driving row: :func:`anchortools.dataset.prompts.driving_prompt`
  (``make-dataset``'s, in its target-point form).

The row has no ``path``: offline it is the driven path ahead (the future), and the model does
not read it. Offline, a window more than ``route_max_offset_m`` from its route falls back to the
driven path (``nav_source`` ``driven``); live there is no driven future, so the route is used
at any distance (an episode ends 15 m off its route).

Two inputs cannot be computed offline's way online, because offline uses the pose *after*
t0: ``accel`` and ``yaw_rate`` (central differences) and the agents' velocities (finite
differences over the neighbouring detections). Online they are backward differences (for the
agents: :class:`LogScene`'s own estimate at the newest frame). None of the three is a model input
of a driving row except the agents' ``vx, vy``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

from anchortools.dataset import prompts as P
from anchortools.dataset.frames import points_to_frame
from anchortools.dataset.scene import AGENT_FEATURES, LogScene
from anchortools.geometry import quat_to_yaw
from anchortools.ingest.messages.extract import _agents_from_msg, pose_from_msg
from anchortools.normalize.route_nav import prepare_route, route_nav_batch
from anchortools.normalize.spec import TrajectorySpec
from anchortools.normalize.windows import window_states
from anchortools.schema import AGENTS_SCHEMA, POSES_SCHEMA

if TYPE_CHECKING:
    from anchortools.images import ImageSpec
    from anchortools.sim.camera import CameraSpec

__all__ = ["LiveFrames", "LiveInputs", "Row"]

#: Agent features mirrored by the ``carla`` export frame (y, heading, vy).
_MIRRORED = np.array([a in ("y", "heading", "vy") for a in AGENT_FEATURES])


@dataclass
class Row:
    """One live input row (ego frame REP-103 unless exported to ``carla``)."""

    t0_ns: int
    history: np.ndarray  # (H, 2)
    speed: float
    accel: float
    yaw_rate: float
    target_point: np.ndarray  # (2,)
    target_point_next: np.ndarray  # (2,)
    command: int
    agents: np.ndarray  # (A, F) float32
    agents_mask: np.ndarray  # (A,) bool
    prompt: str
    pose: tuple[float, float, float]  # world (x, y, yaw) of the ego at t0
    image: np.ndarray | None = None  # (F, 3, H, W) uint8 camera frames, oldest first, t0 last
    image_valid: np.ndarray | None = None  # (F,) bool: False for history before the episode

    def in_frame(self, frame: str) -> Row:
        """The row in a dataset's export frame (``rep103`` or ``carla``: y mirrored)."""
        if frame == "rep103":
            return self
        agents = self.agents.copy()
        agents[:, _MIRRORED] *= -1.0
        return Row(self.t0_ns, points_to_frame(self.history, frame), self.speed, self.accel,
                   -self.yaw_rate, points_to_frame(self.target_point, frame),
                   points_to_frame(self.target_point_next, frame), self.command, agents,
                   self.agents_mask, self.prompt, self.pose, self.image, self.image_valid)


def _stamp(t: int | None) -> int:
    """An odometry message's stamp (ns); a message without one is a TypeError."""
    if t is None:
        raise TypeError("an odometry message without a stamp")
    return int(t)


class LiveInputs:
    """Accumulates the log stream of one episode and builds the row at any logged t0.

    Args:
        spec: the run's trajectory spec (the sample store's).
        route_x, route_y: the scenario's route (world frame ``map``, driving order).
        max_agents: agents per row (the dataset's ``max_agents``).
        keep_s: seconds of stream kept (at least the history plus one step).
    """

    def __init__(self, spec: TrajectorySpec, route_x: np.ndarray, route_y: np.ndarray,
                 max_agents: int, keep_s: float | None = None) -> None:
        self.spec = spec
        route = prepare_route(route_x, route_y, spec)
        if route is None:
            raise ValueError("the episode's route needs at least two distinct points")
        self.route = route
        self.max_agents = int(max_agents)
        need = spec.deriv_history * spec.dt + 2 * spec.dt
        self.keep_ns = round(max(keep_s or 0.0, need) * 1e9)
        self._poses: deque[tuple[int, float, float, float, float]] = deque()
        self._agents: deque[list[tuple]] = deque()  # per frame: rows of AGENTS_SCHEMA

    # -- the stream ---------------------------------------------------------------------------
    def observe(self, odom: dict[str, Any], detections: dict[str, Any]) -> None:
        """Add one logged step: an ``nav_msgs/Odometry`` and a ``Detection3DArray`` message
        (as the recorder builds them), decoded by ingest's readers."""
        t, _frame, _child, p, speed = pose_from_msg("nav_msgs/msg/Odometry", odom)
        t = _stamp(t)
        yaw = float(quat_to_yaw(*p[3:]))
        self._poses.append((t, p[0], p[1], yaw, speed))
        rows = []
        for ta, _f, aid, cat, (x, y, ayaw, ln, wd) in _agents_from_msg(
            "vision_msgs/msg/Detection3DArray", detections
        ):
            rows.append((int(ta if ta is not None else t), aid, cat, x, y, ayaw, ln, wd))
        self._agents.append(rows)
        while self._poses and self._poses[-1][0] - self._poses[0][0] > self.keep_ns:
            self._poses.popleft()
            self._agents.popleft()

    def prefill(self, odom: dict[str, Any], log_dt: float) -> None:
        """Start the stream with a constant-velocity past of the first logged pose (the car
        arrived at its start at its start speed), so a row exists from the first step."""
        t, _frame, _child, p, speed = pose_from_msg("nav_msgs/msg/Odometry", odom)
        t = _stamp(t)
        yaw = float(quat_to_yaw(*p[3:]))
        n = math.ceil(self.keep_ns / 1e9 / log_dt)
        v = 0.0 if not math.isfinite(speed) else speed
        for k in range(n, 0, -1):
            d = -k * log_dt * v
            self._poses.append((int(t - round(k * log_dt * 1e9)), p[0] + d * math.cos(yaw),
                                p[1] + d * math.sin(yaw), yaw, speed))
            self._agents.append([])

    # -- the row ------------------------------------------------------------------------------
    def _tables(self) -> tuple[pa.Table, pa.Table | None]:
        t, x, y, yaw, v = (np.array(c) for c in zip(*self._poses, strict=True))
        n = len(t)
        poses = pa.Table.from_arrays(
            [pa.array(["live"] * n, pa.string()), pa.array(np.zeros(n, np.int32)),
             pa.array(t.astype(np.int64)), pa.array(x, pa.float64()), pa.array(y, pa.float64()),
             pa.array(np.zeros(n)), pa.array(yaw, pa.float64()),
             pa.array(v.astype(np.float32), pa.float32())],
            schema=POSES_SCHEMA,
        )
        rows = [r for frame in self._agents for r in frame]
        if not rows:
            return poses, None
        ta, aid, cat, ax, ay, ayaw, ln, wd = (list(c) for c in zip(*rows, strict=True))
        m = len(rows)
        nan = pa.array(np.full(m, np.nan, np.float32), pa.float32(),
                       mask=np.ones(m, bool))
        agents = pa.Table.from_arrays(
            [pa.array(["live"] * m, pa.string()), pa.array(ta, pa.int64()),
             pa.array(aid, pa.string()), pa.array(cat, pa.string()),
             pa.array(ax, pa.float64()), pa.array(ay, pa.float64()),
             pa.array(ayaw, pa.float64()), pa.array(np.asarray(ln, np.float32), pa.float32()),
             pa.array(np.asarray(wd, np.float32), pa.float32()), nan, nan],
            schema=AGENTS_SCHEMA,
        )
        return poses, agents

    def row(self, t0_ns: int | None = None) -> Row:
        """The input row at ``t0_ns`` (default: the newest logged step)."""
        spec = self.spec
        poses, agents = self._tables()
        t = poses.column("t_ns").to_numpy()
        t0 = int(t[-1] if t0_ns is None else t0_ns)
        x = poses.column("x").to_numpy()
        y = poses.column("y").to_numpy()
        yaw_u = np.unwrap(poses.column("yaw").to_numpy())
        speed = poses.column("speed").to_numpy(zero_copy_only=False).astype(np.float64)
        st = window_states(t, x, y, yaw_u, speed, np.array([t0]), spec)
        x0, y0, yaw0 = float(st.x0[0]), float(st.y0[0]), float(st.yaw0[0])
        # backward differences (offline: central ones, which need the pose after t0)
        tb = (t0 - t[0] - spec.dt_ns) / 1e9
        ts = (t - t[0]) / 1e9
        v_prev = float(np.interp(tb, ts, speed))
        accel = (float(st.speed[0]) - v_prev) / spec.dt
        yaw_rate = (yaw0 - float(np.interp(tb, ts, yaw_u))) / spec.dt
        # normalize's route mode (the windows whose nav_source is "route"), on the one window
        nav = route_nav_batch(self.route, st.x0, st.y0, st.yaw0, spec)
        scene = LogScene("live", poses, agents, None, Path("live"))
        sc = scene.gather(np.array([t0]), spec.steps, spec.dt, max(self.max_agents, 32))
        tp = nav.target_point[0]
        v0 = float(np.float32(st.speed[0]))
        prompt = P.driving_prompt(v0, int(nav.command[0]), tp, False)
        return Row(
            t0_ns=t0,
            history=st.history[0],
            speed=v0,
            accel=accel,
            yaw_rate=yaw_rate,
            target_point=tp,
            target_point_next=nav.target_point_next[0],
            command=int(nav.command[0]),
            agents=sc.agents[0, : self.max_agents],
            agents_mask=sc.mask[0, : self.max_agents],
            prompt=prompt,
            pose=(x0, y0, yaw0),
        )


class LiveFrames:
    """The live camera of a vision run: each frame as its dataset stored it, and its history.

    A frame is :func:`anchortools.sim.camera.render_camera` of the scene with the camera the
    training logs were rendered with, through the dataset's own crop, resize and encoding
    (:func:`anchortools.images.materialise`) and decoded back
    (:func:`~anchortools.images.decode_image`), so the model sees exactly what a dataset row
    holds. (The logs store the frames as PNG, lossless: a logged frame decodes to the render.)
    The pixels do not depend on the dataset's export frame (``carla`` mirrors points only).

    :meth:`window` gives the frames at ``t0 - N p, ..., t0 - p, t0`` (``p`` the camera period,
    ``N`` the dataset's ``history_frames``), as a dataset row's history holds the camera's
    previous frames; a time before the episode's first frame is not valid (a black frame).

    Args:
        camera: the :class:`~anchortools.sim.camera.CameraSpec` of the training logs.
        image_spec: the dataset's :class:`~anchortools.images.ImageSpec`.
        history_frames: ``N``.
        period_ns: the camera period (the training logs' ``1 / camera_hz``).
    """

    def __init__(self, camera: CameraSpec, image_spec: ImageSpec, history_frames: int,
                 period_ns: int) -> None:
        if history_frames < 0:
            raise ValueError(f"history_frames must be >= 0, got {history_frames}")
        if period_ns <= 0:
            raise ValueError(f"the camera period must be positive, got {period_ns} ns")
        self.camera = camera
        self.image_spec = image_spec
        self.history_frames = int(history_frames)
        self.period_ns = int(period_ns)
        self._frames: dict[int, np.ndarray] = {}  # t_ns -> (3, H, W) uint8

    def frame(self, scene: Any) -> np.ndarray:
        """The scene's frame now, ``(H, W, 3)`` uint8, as the dataset stores it."""
        from anchortools.images import decode_image, materialise
        from anchortools.sim.camera import render_camera

        return decode_image(materialise(render_camera(scene, self.camera), self.image_spec))

    def observe(self, t_ns: int, scene: Any) -> None:
        """Render the frame at ``t_ns``; frames older than the history needs are dropped."""
        self._frames[int(t_ns)] = np.ascontiguousarray(self.frame(scene).transpose(2, 0, 1))
        oldest = int(t_ns) - self.history_frames * self.period_ns
        for t in [t for t in self._frames if t < oldest]:
            del self._frames[t]

    def window(self, t0_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """``(image (F, 3, H, W) uint8, valid (F,) bool)`` at ``t0_ns`` (F = 1 + N, oldest
        first, ``t0`` last; frames not rendered are black and not valid).

        Raises:
            KeyError: the frame at ``t0_ns`` itself was not observed.
        """
        if int(t0_ns) not in self._frames:
            raise KeyError(f"no camera frame observed at t0 {t0_ns}")
        now = self._frames[int(t0_ns)]
        times = [int(t0_ns) - k * self.period_ns for k in range(self.history_frames, -1, -1)]
        valid = np.array([t in self._frames for t in times], dtype=bool)
        image = np.stack([self._frames.get(t, np.zeros_like(now)) for t in times])
        return image, valid
