"""Scripted road users for the scenarios' critical events: a lead that brakes hard, a cut-in.

Both are highway-env :class:`~highway_env.vehicle.behavior.IDMVehicle` s that drive normally
(IDM, no lane changes of their own) until their event, then do the one thing a scenario needs
from them. Their clock is their own ``timer`` (seconds since they were created, advanced by
``step``), which starts at 0 with the episode.

Importing this module imports highway-env (the ``sim`` extra).
"""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

__all__ = ["BrakingVehicle", "CutInVehicle"]


class _Scripted(IDMVehicle):
    speed: float  # set by highway-env's Vehicle (untyped); declared for the type checker

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("enable_lane_change", False)
        super().__init__(*args, **kwargs)
        self.clock = 0.0
        self.event_t: float | None = None  # when the event happened (s), for the logs

    def step(self, dt: float) -> None:
        self.clock += dt
        super().step(dt)
        self.speed = max(self.speed, 0.0)  # brake to a stop, never through it


class BrakingVehicle(_Scripted):
    """Drives by IDM, then at ``brake_at`` s brakes at ``decel`` m/s² to ``stop_speed``, holds
    that for ``hold`` s and drives on by IDM."""

    def __init__(self, *args, brake_at: float, decel: float, hold: float,
                 stop_speed: float = 0.0, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.brake_at, self.decel, self.hold = float(brake_at), float(decel), float(hold)
        self.stop_speed = float(stop_speed)
        self._stopped_at: float | None = None

    def act(self, action: dict | str | None = None) -> None:
        super().act()
        if self.crashed or self.clock < self.brake_at:
            return
        if self.event_t is None:
            self.event_t = self.clock
        if self._stopped_at is None and self.speed <= self.stop_speed + 0.05:
            self._stopped_at = self.clock
        if self._stopped_at is not None and self.clock >= self._stopped_at + self.hold:
            return  # released: IDM again
        dt = 0.1
        target = -self.decel if self._stopped_at is None else 0.0
        floor = (self.stop_speed - self.speed) / dt  # do not brake below the stop speed
        self.action["acceleration"] = float(max(target, min(floor, 0.0)))

    @property
    def released(self) -> bool:
        """Braked, held, and driving on."""
        return self._stopped_at is not None and self.clock >= self._stopped_at + self.hold


class CutInVehicle(_Scripted):
    """Drives by IDM in its lane until ``victim`` (the ego) is within ``gap`` metres behind it
    (bumper to bumper, along the road) and ``after`` s have passed; then changes into the
    victim's lane at once, whatever the gap, and keeps its speed there."""

    def __init__(self, *args, victim: Vehicle, gap: float, after: float = 2.0,
                 **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.victim, self.gap, self.after = victim, float(gap), float(after)

    def act(self, action: dict | str | None = None) -> None:
        if self.event_t is None and self.clock >= self.after and not self.crashed:
            ego = self.victim
            ahead = float(np.dot(self.position - ego.position, ego.direction))
            bumper = ahead - 0.5 * (self.LENGTH + ego.LENGTH)
            if 0.0 < bumper <= self.gap and ego.lane_index[:2] == self.lane_index[:2]:
                self.target_lane_index = ego.lane_index
                self.event_t = self.clock
        super().act()
