"""The trajectory spec: what one sample holds and how it is made (with named presets).

Every field lands in the sample store's ``manifest.json`` (``spec``), so a later stage can check
that it reads the samples it expects.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

__all__ = ["PRESETS", "TrajectorySpec", "from_preset"]

SMOOTHERS = ("none", "savgol")
PATH_SHORT = ("pad", "drop")


@dataclass(frozen=True)
class TrajectorySpec:
    """How windows are cut, resampled and labelled (SI units; angles in degrees where named so).

    Attributes:
        preset: the preset the spec started from (``simlingo``, ``navsim``) or ``None``.
        steps: future waypoints ``T`` at ``dt, 2 dt, ... T dt`` after t0 (t0 excluded).
        dt: seconds between waypoints.
        history_steps: past waypoints ``H`` at ``-H dt ... -dt`` (oldest first).
        path_points: points ``P`` of the driven path, ``path_spacing_m`` apart in arc length,
            the first one the origin (SimLingo's ``equal_spacing_route``).
        path_spacing_m: arc-length spacing of the path.
        path_short: when the segment ends before ``(P-1) * spacing`` of path: ``pad`` (repeat the
            last driven point, counted as ``path_padded``) or ``drop`` (counted as ``path_short``).
        stride_s: spacing of the t0 grid inside a segment (anchored at the segment's first pose).
        smooth: ``none`` or ``savgol`` (Savitzky-Golay on x, y of each segment before resampling).
        savgol_window_s: Savitzky-Golay window in seconds (made an odd number of poses).
        savgol_polyorder: Savitzky-Golay polynomial order.
        target_min_m: a route node closer than this (Euclidean) is passed (SimLingo: 7.5 m).
        target_max_m: the route planner looks at nodes up to this cumulative distance (50 m).
        route_spacing_m: spacing of the world-fixed route nodes along the driven path.
        route_min_step_m: driven poses closer than this to the previous kept one are skipped when
            the route polyline is built (GNSS jitter while stopped).
        command_distance_m: route length ahead of the ego the command is read from.
        route_max_offset_m: a log's route farther than this from the ego at t0 is not used
            for that window (the driven path stands in, counted as ``route_far``).
        turn_deg: heading change of the route over that length above which it is a turn.
        lane_change_max_deg: heading change below which a lateral shift may be a lane change.
        lane_change_min_m, lane_change_max_m: lateral shift (beyond what a constant-curvature arc
            with the same heading change explains) that counts as a lane change.
        drop_stationary: drop windows whose every point stays within ``stationary_m`` of t0.
        stationary_m: the stationary threshold.
        max_speed: windows with a step speed above this (m/s) are dropped as implausible.
        max_accel: windows with an acceleration magnitude above this (m/s^2) are dropped.
    """

    preset: str | None = "simlingo"
    steps: int = 10
    dt: float = 0.25
    history_steps: int = 4
    path_points: int = 20
    path_spacing_m: float = 1.0
    path_short: str = "pad"
    stride_s: float = 0.5
    smooth: str = "none"
    savgol_window_s: float = 1.0
    savgol_polyorder: int = 2
    target_min_m: float = 7.5
    target_max_m: float = 50.0
    route_spacing_m: float = 10.0
    route_min_step_m: float = 0.1
    command_distance_m: float = 40.0
    route_max_offset_m: float = 10.0
    turn_deg: float = 45.0
    lane_change_max_deg: float = 5.0
    lane_change_min_m: float = 2.5
    lane_change_max_m: float = 4.5
    drop_stationary: bool = False
    stationary_m: float = 0.5
    max_speed: float = 70.0
    max_accel: float = 15.0

    def __post_init__(self) -> None:
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise ValueError(msg)

        for name in ("steps", "path_points"):
            need(int(getattr(self, name)) >= 1, f"{name} must be >= 1, got {getattr(self, name)}")
        need(
            self.history_steps >= 1,
            f"history_steps must be >= 1 (a zero-width list column), got {self.history_steps}",
        )
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float):
                need(math.isfinite(v), f"{f.name} must be finite, got {v}")
        for name in (
            "dt",
            "path_spacing_m",
            "stride_s",
            "savgol_window_s",
            "route_spacing_m",
            "command_distance_m",
            "route_max_offset_m",
            "max_speed",
            "max_accel",
        ):
            need(getattr(self, name) > 0, f"{name} must be > 0, got {getattr(self, name)}")
        need(self.route_min_step_m >= 0, "route_min_step_m must be >= 0")
        need(self.stationary_m >= 0, "stationary_m must be >= 0")
        need(round(self.dt * 1e9) >= 1 and round(self.stride_s * 1e9) >= 1, "dt, stride too small")
        need(self.smooth in SMOOTHERS, f"smooth must be one of {SMOOTHERS}, got {self.smooth!r}")
        need(
            self.path_short in PATH_SHORT,
            f"path_short must be one of {PATH_SHORT}, got {self.path_short!r}",
        )
        need(self.savgol_polyorder >= 0, "savgol_polyorder must be >= 0")
        need(0 < self.target_min_m < self.target_max_m, "need 0 < target_min_m < target_max_m")
        need(
            self.target_min_m + self.route_spacing_m <= self.target_max_m,
            "need target_min_m + route_spacing_m <= target_max_m (the target point must be "
            "reachable within target_max_m)",
        )
        need(0 < self.turn_deg < 180, "turn_deg must be in (0, 180)")
        need(
            0 < self.lane_change_max_deg <= self.turn_deg,
            "lane_change_max_deg must be in (0, turn_deg]",
        )
        need(
            0 < self.lane_change_min_m < self.lane_change_max_m,
            "need 0 < lane_change_min_m < lane_change_max_m",
        )

    @property
    def dt_ns(self) -> int:
        """``dt`` in integer nanoseconds."""
        return round(self.dt * 1e9)

    @property
    def stride_ns(self) -> int:
        """``stride_s`` in integer nanoseconds."""
        return round(self.stride_s * 1e9)

    @property
    def deriv_history(self) -> int:
        """Past grid steps a window needs: ``history_steps``, at least 1 for central differences."""
        return max(self.history_steps, 1)

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (the manifest's ``spec``)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrajectorySpec:
        """Inverse of :meth:`to_dict` (unknown keys are an error)."""
        known = {f.name for f in fields(cls)}
        extra = set(d) - known
        if extra:
            raise ValueError(f"unknown spec fields: {sorted(extra)}")
        return cls(**d)


#: Named starting points: SimLingo's 10 x 0.25 s speed waypoints and NAVSIM's 8 x 0.5 s poses.
PRESETS: dict[str, TrajectorySpec] = {
    "simlingo": TrajectorySpec(preset="simlingo", steps=10, dt=0.25, history_steps=4),
    "navsim": TrajectorySpec(preset="navsim", steps=8, dt=0.5, history_steps=4),
}


def from_preset(name: str = "simlingo", **overrides: Any) -> TrajectorySpec:
    """The preset ``name`` with the given fields replaced (``None`` values are ignored).

    Raises:
        ValueError: an unknown preset or field, or an invalid value.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r} (choose from {sorted(PRESETS)})")
    given = {k: v for k, v in overrides.items() if v is not None}
    known = {f.name for f in fields(TrajectorySpec)}
    extra = set(given) - known
    if extra:
        raise ValueError(f"unknown spec fields: {sorted(extra)}")
    return replace(PRESETS[name], **given)
