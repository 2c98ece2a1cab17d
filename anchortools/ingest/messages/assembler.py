"""The decoded messages of one log collected and turned into a :class:`RawLog`."""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from anchortools.errors import InputError
from anchortools.geometry import quat_to_yaw, to_world, wrap_angle
from anchortools.ingest.base import (
    AgentArrays,
    FrameRefs,
    IngestOptions,
    PoseArrays,
    RawLog,
    RouteArrays,
)
from anchortools.ingest.cdr_fast import FAST_TYPES
from anchortools.ingest.messages.clock import choose_clock
from anchortools.ingest.messages.duck import _Attr, _g, _header, _pose7
from anchortools.ingest.messages.extract import (
    _agents_from_msg,
    _frame_from_msg,
    fix_from_msg,
    pose_from_msg,
    transforms_from_msg,
)
from anchortools.ingest.messages.gnss import fixes_to_enu
from anchortools.ingest.messages.ranking import (
    RouteSource,
    _is_static_topic,
    choose_pose_source,
    rank_route_sources,
)
from anchortools.ingest.messages.tf import _Edge, solve_tf_chain
from anchortools.ingest.messages.type_names import (
    _AGENT_TYPES,
    _TF_TYPES,
    FRAME_TYPES,
    canonical_type,
)

__all__ = ["LogAssembler"]


class _Cols:
    """Column chunks: per-message rows appended, vectorised chunks appended."""

    def __init__(self, names: tuple[str, ...]) -> None:
        self.names = names
        self.rows: list[tuple] = []
        self.chunks: list[dict[str, np.ndarray]] = []

    def flush(self) -> None:
        if self.rows:
            a = np.array(self.rows, dtype=object)
            self.chunks.append({n: a[:, i] for i, n in enumerate(self.names)})
            self.rows = []

    def get(self, name: str, dtype: Any) -> np.ndarray:
        self.flush()
        if not self.chunks:
            return np.zeros(0, dtype=dtype)
        return np.concatenate([np.asarray(c[name]).astype(dtype) for c in self.chunks])

    def __len__(self) -> int:
        return len(self.rows) + sum(len(c[self.names[0]]) for c in self.chunks)


_POSE_COLS = ("h", "log", "x", "y", "z", "qx", "qy", "qz", "qw", "speed")


class LogAssembler:
    """Collect decoded messages of one log and turn them into a :class:`RawLog`.

    Args:
        path: the log (named in errors).
        topics: ``{topic: message type}`` of the whole log (any spelling of the type).
        options: the ingest options (``topic``, ``clock``, ``agents_topic``).
        counts: ``{topic: message count}`` where known (used to rank pose sources).

    Raises:
        InputError: no pose source, or ``options.topic`` absent / not a pose type.
    """

    def __init__(
        self,
        path: str | Path,
        topics: Mapping[str, str],
        options: IngestOptions | None = None,
        counts: Mapping[str, int] | None = None,
    ) -> None:
        self.path = Path(path)
        self.options = options or IngestOptions()
        self.topics = {t: canonical_type(y) for t, y in topics.items()}
        self.counts = dict(counts or {})
        self.source, cands = choose_pose_source(path, topics, counts, self.options.topic)
        self.candidates = cands
        self._roles: dict[str, str] = {}
        s = self.source
        if s.role == "tf":
            fam = _TF_TYPES
            for t, ct in self.topics.items():
                if ct in fam and (t == s.topic or _is_static_topic(t)):
                    self._roles[t] = "tf_static" if _is_static_topic(t) else "tf"
        else:
            self._roles[s.topic] = s.role
        for t, ct in self.topics.items():
            if ct in _AGENT_TYPES and (self.options.agents_topic in (None, t)):
                self._roles.setdefault(t, "agents")
            elif ct in FRAME_TYPES:
                self._roles.setdefault(t, "frames")
        self.route_candidates = rank_route_sources(self.topics, self.counts)
        self.route_source: RouteSource | None = None
        forced = self.options.route_topic
        if forced is not None:
            names = [forced, "/" + forced.lstrip("/"), forced.lstrip("/")]
            hit = [r for r in self.route_candidates if r.topic in names]
            if not hit:
                listed = ", ".join(r.topic for r in self.route_candidates) or "none"
                raise InputError(self.path, f"route topic {forced!r} is not a nav_msgs/Path "
                                            f"topic of this log; route candidates: {listed}")
            self.route_source = hit[0]
        elif self.route_candidates:
            self.route_source = self.route_candidates[0]
        if self.route_source is not None:
            self._roles.setdefault(self.route_source.topic, "route")
        self._routes: list[tuple[int, int, str, np.ndarray]] = []
        self._pose = _Cols(_POSE_COLS)
        self._frame_ids: Counter[str] = Counter()
        self._child_ids: Counter[str] = Counter()
        self._fix = _Cols(("h", "log", "status", "lat", "lon", "alt"))
        self._dyn: dict[tuple[str, str], _Edge] = defaultdict(_Edge)
        self._static: dict[tuple[str, str], tuple[float, ...]] = {}
        self._agents: list[tuple] = []
        self._frames: list[tuple[int, int | None, str, str, int]] = []
        self._frame_count: Counter[str] = Counter()
        self.warnings: list[str] = []
        self.skipped = 0

    # -- what to decode
    def role(self, topic: str) -> str | None:
        """``pose``, ``tf``, ``tf_static``, ``gnss``, ``agents``, ``frames``, ``route`` or None."""
        return self._roles.get(topic)

    def wants(self, topic: str) -> bool:
        """Whether messages of ``topic`` are needed at all."""
        return topic in self._roles

    def fast_type(self, topic: str) -> str | None:
        """The canonical type when raw bytes of ``topic`` may go to ``cdr_fast`` decoders."""
        ct = self.topics.get(topic)
        if self._roles.get(topic) in ("pose", "gnss") and ct in FAST_TYPES:
            return ct
        return None

    @property
    def decode_topics(self) -> list[str]:
        """Topics whose messages must be decoded (everything :meth:`wants`)."""
        return sorted(self._roles)

    # -- adding
    def add(
        self, topic: str, msg: Any, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        """Add one decoded message (duck-typed object or JSON dict) logged at ``log_time_ns``."""
        role = self._roles.get(topic)
        if role is None:
            return
        if isinstance(msg, Mapping):
            msg = _Attr(msg)
        ct = self.topics[topic]
        log_time_ns = int(log_time_ns)
        if role == "pose":
            t, frame, child, p, speed = pose_from_msg(ct, msg)
            self._pose.rows.append((t if t is not None else 0, log_time_ns, *p, speed))
            self._frame_ids[frame] += 1
            self._child_ids[child] += 1
        elif role in ("tf", "tf_static"):
            for t, parent, child, v in transforms_from_msg(ct, msg):
                if role == "tf_static":
                    self._static[(parent, child)] = v
                else:
                    e = self._dyn[(parent, child)]
                    e.h.append(t if t is not None else 0)
                    e.log.append(log_time_ns)
                    e.v.append(v)
        elif role == "gnss":
            t, frame, status, lat, lon, alt = fix_from_msg(ct, msg)
            self._fix.rows.append((t if t is not None else 0, log_time_ns, status, lat, lon, alt))
            self._frame_ids[frame] += 1
        elif role == "agents":
            for t, frame, aid, cat, vals in _agents_from_msg(ct, msg):
                t = t if t is not None else 0
                self._agents.append((t, log_time_ns, frame, aid, cat, *vals))
        elif role == "frames":
            t, fmt = _frame_from_msg(ct, msg)
            self.add_frame(topic, log_time_ns, t, fmt)
        elif role == "route":
            t, frame = _header(msg)
            pts = [_pose7(_g(p, "pose"))[:2] for p in (_g(msg, "poses") or [])]
            xy = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
            self._routes.append((t if t is not None else 0, log_time_ns, frame, xy))

    def add_decoded(self, topic: str, cols: Mapping[str, Any], log_time_ns: Any) -> None:
        """Add a batch decoded by :mod:`anchortools.ingest.cdr_fast` (same topic, read order)."""
        role = self._roles.get(topic)
        log = np.asarray(log_time_ns, dtype=np.int64)
        n = len(log)
        if role == "pose":
            speed = (
                np.sqrt(cols["vx"] ** 2 + cols["vy"] ** 2 + cols["vz"] ** 2)
                if "vx" in cols else np.full(n, np.nan)
            )
            self._pose.flush()
            chunk = {k: cols[k] for k in ("x", "y", "z", "qx", "qy", "qz", "qw")}
            chunk.update(h=cols["stamp_ns"], log=log, speed=speed)
            self._pose.chunks.append(chunk)
            self._frame_ids[cols.get("frame_id", "")] += n
            self._child_ids[cols.get("child_frame_id", "")] += n
        elif role == "gnss":
            self._fix.flush()
            self._fix.chunks.append({
                "h": cols["stamp_ns"], "log": log, "status": cols["status"],
                "lat": cols["latitude"], "lon": cols["longitude"], "alt": cols["altitude"],
            })
            self._frame_ids[cols.get("frame_id", "")] += n
        else:
            raise ValueError(f"topic {topic!r} has role {role!r}: no vectorised batches")

    def add_frame(
        self, topic: str, log_time_ns: int, header_ns: int | None = None, fmt: str = "",
        offset: int | None = None,
    ) -> None:
        """Add a camera-frame reference (no pixels); ``offset`` defaults to the message's
        index within its topic."""
        k = self._frame_count[topic]
        self._frame_count[topic] += 1
        loc = k if offset is None else offset
        self._frames.append((int(log_time_ns), header_ns, topic, fmt, loc))

    # -- finishing
    def _clock(self, h: np.ndarray, log: np.ndarray) -> str:
        clock, warn = choose_clock(h, log, self.options.clock)
        if warn:
            self.warnings.append(f"{self.source.topic}: {warn}")
        return clock

    def finish(self, log_id: str, source: str | Path, format: str) -> RawLog:
        """Build the :class:`RawLog` (poses in read order)."""
        s = self.source
        info: dict[str, Any] = {
            "candidates": [c.as_dict() for c in self.candidates if c.topic != s.topic],
        }
        pose_source: dict[str, Any] = {"topic": s.topic, "type": s.type}
        if s.role == "pose":
            poses, clock = self._finish_pose(pose_source)
            world = pose_source["frame"]
        elif s.role == "tf":
            poses, clock, world = self._finish_tf(pose_source, info)
        else:
            poses, clock, world = self._finish_gnss(pose_source, info)
        if len(poses) == 0:
            raise InputError(self.path, f"pose source {s.topic} [{s.type}] yielded no poses")
        info.update(pose_source=pose_source, clock=clock, world_frame=world or "unknown")
        info["pose_count"] = len(poses)
        agents = self._finish_agents(poses, clock, world, pose_source.get("child_frame", ""), info)
        frames = self._finish_frames(clock)
        if frames is not None:
            info["frame_topics"] = dict(self._frame_count)
        routes = self._finish_routes(poses, clock, world, pose_source.get("child_frame", ""), info)
        return RawLog(log_id=log_id, source=Path(source), format=format, poses=poses,
                      agents=agents, frames=frames, info=info, warnings=list(self.warnings),
                      routes=routes)

    def _finish_routes(
        self, poses: PoseArrays, clock: str, world: str, base: str, info: dict[str, Any]
    ) -> RouteArrays | None:
        """Route messages in the world frame, in time order (``info["route_source"]``)."""
        rs = self.route_source
        others = [r.as_dict() for r in self.route_candidates if rs is None or r.topic != rs.topic]
        if rs is None:
            info["route_source"] = None
            return None
        kept: list[tuple[int, np.ndarray]] = []
        skipped: Counter[str] = Counter()
        order = np.argsort(poses.t_ns, kind="stable")
        pt = poses.t_ns[order]
        frames_seen: Counter[str] = Counter()
        for h, log_t, frame, xy in self._routes:
            t = h if clock == "header" else log_t
            frames_seen[frame] += 1
            if clock == "header" and h <= 0:
                skipped["no header stamp"] += 1
                continue
            xy = xy[np.isfinite(xy).all(axis=1)]
            if len(xy) == 0:
                skipped["no points"] += 1
                continue
            f = frame.lstrip("/")
            if f == "" or f == world.lstrip("/"):
                kept.append((t, xy))
            elif base and f == base.lstrip("/"):
                if len(pt) == 0 or not pt[0] <= t <= pt[-1]:
                    skipped["body frame, outside the poses' time range"] += 1
                    continue
                ex = float(np.interp(t, pt, poses.x[order]))
                ey = float(np.interp(t, pt, poses.y[order]))
                eyaw = float(np.interp(t, pt, np.unwrap(poses.yaw[order])))
                kept.append((t, np.stack(to_world(xy[:, 0], xy[:, 1], ex, ey, eyaw), axis=1)))
            else:
                skipped[f"frame {frame!r} is neither {world!r} nor {base!r}"] += 1
        for why, n in sorted(skipped.items()):
            self.warnings.append(f"{rs.topic}: {n} route message(s) skipped ({why})")
        info["route_source"] = {
            "topic": rs.topic, "type": rs.type,
            "frame": frames_seen.most_common(1)[0][0] if frames_seen else "",
            "messages": len(kept), "points": int(sum(len(xy) for _, xy in kept)),
            "skipped": int(sum(skipped.values())), "candidates": others,
        }
        if not kept:
            return None
        kept.sort(key=lambda m: m[0])
        sizes = [len(xy) for _, xy in kept]
        allxy = np.concatenate([xy for _, xy in kept])
        return RouteArrays(
            t_ns=np.repeat([t for t, _ in kept], sizes),
            seq=np.repeat(np.arange(len(kept)), sizes),
            point=np.concatenate([np.arange(k) for k in sizes]),
            x=allxy[:, 0], y=allxy[:, 1],
        )

    def _finish_pose(self, ps: dict[str, Any]) -> tuple[PoseArrays, str]:
        c = self._pose
        h, log = c.get("h", np.int64), c.get("log", np.int64)
        clock = self._clock(h, log)
        t = h if clock == "header" else log
        q = [c.get(k, np.float64) for k in ("qx", "qy", "qz", "qw")]
        yaw = quat_to_yaw(*q) if len(t) else np.zeros(0)
        ps["frame"] = self._frame_ids.most_common(1)[0][0] if self._frame_ids else ""
        child = self._child_ids.most_common(1)[0][0] if self._child_ids else ""
        ps["child_frame"] = child
        return PoseArrays(t, c.get("x", np.float64), c.get("y", np.float64),
                          c.get("z", np.float64), yaw, c.get("speed", np.float64)), clock

    def _finish_tf(self, ps: dict[str, Any], info: dict[str, Any]) -> tuple[PoseArrays, str, str]:
        if not self._dyn:
            raise InputError(self.path, f"{self.source.topic}: no dynamic transforms, no TF chain")
        # clock on the link with the most messages nearest to a base frame: decide on all links
        probe = solve_tf_chain(
            {k: (np.asarray(e.h, np.int64), np.asarray(e.v)) for k, e in self._dyn.items()},
            {k: np.asarray(v) for k, v in self._static.items()},
        )
        assert probe is not None
        e = self._dyn[probe["stamp_edge"]]
        clock = self._clock(np.asarray(e.h, np.int64), np.asarray(e.log, np.int64))
        if clock == "log":
            probe = solve_tf_chain(
                {k: (np.asarray(e.log, np.int64), np.asarray(e.v)) for k, e in self._dyn.items()},
                {k: np.asarray(v) for k, v in self._static.items()},
            )
            assert probe is not None
        ps.update(frame=probe["root"], child_frame=probe["base"], chain=probe["chain"],
                  static_links=probe["static_links"],
                  static_topics=[t for t, r in self._roles.items() if r == "tf_static"])
        if probe["dropped"]:
            self.warnings.append(
                f"{self.source.topic}: {probe['dropped']} poses outside the time range of a "
                "TF link were dropped (no extrapolation)"
            )
        info["tf_dropped"] = probe["dropped"]
        n = len(probe["t_ns"])
        poses = PoseArrays(probe["t_ns"], probe["x"], probe["y"], probe["z"], probe["yaw"],
                           np.full(n, np.nan))
        return poses, clock, probe["root"]

    def _finish_gnss(self, ps: dict[str, Any], info: dict[str, Any]) -> tuple[PoseArrays, str, str]:
        c = self._fix
        h, log = c.get("h", np.int64), c.get("log", np.int64)
        status = c.get("status", np.int64)
        lat, lon, alt = (c.get(k, np.float64) for k in ("lat", "lon", "alt"))
        good = (status >= 0) & np.isfinite(lat) & np.isfinite(lon) & np.isfinite(alt)
        info["gnss_skipped"] = {"no_fix": int((status < 0).sum()),
                                "nan": int((~(np.isfinite(lat) & np.isfinite(lon))).sum())}
        ps["frame"] = self._frame_ids.most_common(1)[0][0] if self._frame_ids else ""
        ps["child_frame"] = ps["frame"]
        if not good.any():
            raise InputError(self.path, f"{self.source.topic}: no valid GNSS fix")
        clock = self._clock(h[good], log[good])
        t = (h if clock == "header" else log)[good]
        enu = fixes_to_enu(lat[good], lon[good], alt[good])
        lat0, lon0, alt0 = enu["origin"]
        world = f"enu@{lat0:.7f},{lon0:.7f},{alt0:.2f}"
        info["yaw_source"] = "direction of motion (> 0.5 m between fixes), carried forward"
        info["yaw_measured"] = enu["yaw_measured"]
        info["yaw_carried"] = enu["yaw_carried"]
        if enu["yaw_carried"]:
            self.warnings.append(
                f"{self.source.topic}: yaw from the direction of motion; carried forward on "
                f"{enu['yaw_carried']} of {len(t)} fixes that moved <= 0.5 m"
            )
        return PoseArrays(t, enu["x"], enu["y"], enu["z"], enu["yaw"], np.full(len(t), np.nan)), \
            clock, world

    def _finish_agents(
        self, poses: PoseArrays, clock: str, world: str, base: str, info: dict[str, Any]
    ) -> AgentArrays | None:
        if not self._agents:
            return None
        rows = self._agents
        t = np.array([r[0] if clock == "header" else r[1] for r in rows], dtype=np.int64)
        frames = [r[2] for r in rows]
        aid = np.array([r[3] for r in rows], dtype=object)
        cat = np.array([r[4] for r in rows], dtype=object)
        v = np.array([r[5:] for r in rows], dtype=np.float64)
        x, y, yaw = v[:, 0].copy(), v[:, 1].copy(), v[:, 2].copy()
        keep = np.ones(len(rows), dtype=bool)
        in_base = np.array([f.lstrip("/") == base.lstrip("/") and f != "" for f in frames])
        in_world = np.array([f.lstrip("/") == world.lstrip("/") or f == "" for f in frames])
        if in_base.any():
            order = np.argsort(poses.t_ns, kind="stable")
            pt = poses.t_ns[order]
            tb = t[in_base]
            inside = (tb >= pt[0]) & (tb <= pt[-1])
            ex = np.interp(tb, pt, poses.x[order])
            ey = np.interp(tb, pt, poses.y[order])
            eyaw = np.interp(tb, pt, np.unwrap(poses.yaw[order]))
            x[in_base], y[in_base] = to_world(x[in_base], y[in_base], ex, ey, eyaw)
            yaw[in_base] = yaw[in_base] + eyaw
            sub = keep[in_base]
            sub &= inside
            keep[in_base] = sub
        other = ~(in_base | in_world)
        if other.any():
            bad = sorted({f for f, o in zip(frames, other, strict=True) if o})
            self.warnings.append(f"agents in frames {bad} (not {world} or {base}) were skipped")
            keep &= ~other
        if not keep.any():
            return None
        t, aid, cat, x, y, yaw = t[keep], aid[keep], cat[keep], x[keep], y[keep], yaw[keep]
        length, width = v[keep, 3], v[keep, 4]
        vx, vy = np.full(len(t), np.nan), np.full(len(t), np.nan)
        untracked = np.array([a.startswith("#") for a in aid])
        for a in np.unique(aid[~untracked]):
            idx = np.flatnonzero(aid == a)
            idx = idx[np.argsort(t[idx], kind="stable")]
            tt = t[idx].astype(np.float64) / 1e9
            if len(idx) >= 2 and np.all(np.diff(tt) > 0):
                vx[idx] = np.gradient(x[idx], tt)
                vy[idx] = np.gradient(y[idx], tt)
        if untracked.any():
            self.warnings.append(f"{int(untracked.sum())} detections without a tracking id")
        info["agents_velocity"] = "finite differences of each id's track"
        return AgentArrays(t, aid, cat, x, y, wrap_angle(yaw), length, width, vx, vy)

    def _finish_frames(self, clock: str) -> FrameRefs | None:
        if not self._frames:
            return None
        fr = self._frames
        t = np.array([(r[1] if (clock == "header" and r[1]) else r[0]) for r in fr], np.int64)
        return FrameRefs(t, [r[2] for r in fr], [r[3] for r in fr],
                         np.array([r[4] for r in fr], dtype=np.int64))
