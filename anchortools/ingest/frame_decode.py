"""Camera frame references (the store's ``frames/`` rows, a dataset row's ``frame_ref``) to
pixels.

``read_frames(refs)`` groups the references by ``(source, sensor)``, opens each source once
(:func:`~anchortools.ingest.frame_sources.open_source`), fetches only the referenced messages
by their index within the topic, and decodes them (:mod:`anchortools.ingest.image_messages`).
A reference whose ``offset`` is -1 names an image file (``source``), read as it is.

Nothing that can be read is lost to a bad neighbour: each frame that cannot be returned is
``None`` and counted under one reason, and each ``(source, sensor, reason)`` gets one warning
line with its count. A fetched message whose header stamp and log time both differ from the
reference's ``t_ns`` is not returned (``mismatch``): the log is not the one ingested.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from anchortools.errors import one_line
from anchortools.images import decode_image
from anchortools.ingest.frame_sources import (
    FrameSource,
    RawFrame,
    SourceError,
    TopicMissing,
    open_source,
)
from anchortools.ingest.image_messages import (
    CorruptFrame,
    ImageMsg,
    UnknownEncoding,
    image_from_object,
    parse_ros_image,
    to_rgb,
)
from anchortools.ingest.messages import FRAME_TYPES

__all__ = ["REASONS", "FrameRead", "read_frames"]

#: Why a requested frame is ``None`` (each a key of :attr:`FrameRead.counts`).
REASONS = ("missing", "corrupt", "unknown_encoding", "mismatch")


@dataclass
class FrameRead:
    """What :func:`read_frames` returns.

    Attributes:
        frames: one entry per reference: ``(H, W, 3)`` uint8 RGB, or ``None`` where the
            reference is ``None`` or the frame could not be read.
        warnings: one line per ``(source, sensor, reason)`` with its count.
        counts: ``requested`` (references that are not ``None``), ``decoded``, ``no_ref``
            (``None`` references) and one count per :data:`REASONS`: ``missing`` (source,
            topic or message index absent), ``corrupt``, ``unknown_encoding``, ``mismatch``.
            ``requested == decoded + missing + corrupt + unknown_encoding + mismatch``.
    """

    frames: list[np.ndarray | None]
    warnings: list[str] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)


@dataclass
class _Ref:
    i: int  # position in the request
    offset: int
    t_ns: int | None
    path: str = ""  # the image file, for offset -1


class _Tally:
    """Failures per (place, sensor, reason): counts and a few details for the warning line."""

    def __init__(self) -> None:
        self.counts: Counter[str] = Counter()
        self.lines: dict[tuple[str, str, str], list[str]] = defaultdict(list)
        self.asked: Counter[tuple[str, str]] = Counter()

    def fail(self, place: str, sensor: str, reason: str, detail: str, n: int = 1) -> None:
        self.counts[reason] += n
        self.lines[place, sensor, reason].extend([detail] * n)

    def warnings(self) -> list[str]:
        out = []
        for (place, sensor, reason), details in self.lines.items():
            shown = Counter(details).most_common(3)
            why = "; ".join(f"{d} (x{k})" if k > 1 else d for d, k in shown)
            more = len(set(details)) - len(shown)
            if more > 0:
                why += f"; and {more} other cause(s)"
            asked = self.asked[place, sensor]
            out.append(f"{place} [{sensor}]: {len(details)} of {asked} frame(s) "
                       f"{reason.replace('_', ' ')}: {why}")
        return out


def _parse_ref(r: Mapping[str, Any]) -> tuple[str, str, int, int | None]:
    """``(source, sensor, offset, t_ns)``; ValueError if a field is absent or ill-typed."""
    try:
        t = r.get("t_ns")
        return (str(r["source"]), str(r.get("sensor") or ""), int(r["offset"]),
                None if t is None else int(t))
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"malformed frame reference ({type(err).__name__}: {err})") from None


def read_frames(refs: Sequence[Mapping[str, Any] | None]) -> FrameRead:
    """Decode the camera frames ``refs`` point at (see the module docstring).

    Args:
        refs: ``{source, sensor, t_ns, format, offset}`` mappings (a ``frames/`` row or a
            dataset row's ``frame_ref``), or ``None``.

    Returns:
        A :class:`FrameRead` with one frame (or ``None``) per reference, in order.
    """
    out: list[np.ndarray | None] = [None] * len(refs)
    tally = _Tally()
    groups, files = _group(refs, tally)
    for source, sensors in groups.items():
        _read_source(source, sensors, out, tally)
    for sensor, items in files.items():
        _read_files(sensor, items, out, tally)
    n_ref = sum(r is not None for r in refs)
    counts = {"requested": n_ref, "decoded": sum(f is not None for f in out),
              "no_ref": len(refs) - n_ref}
    counts.update({k: tally.counts.get(k, 0) for k in REASONS})
    return FrameRead(out, tally.warnings(), counts)


def _group(refs: Sequence[Mapping[str, Any] | None], tally: _Tally
           ) -> tuple[dict[str, dict[str, list[_Ref]]], dict[str, list[_Ref]]]:
    """``({source: {sensor: refs}}, {sensor: image-file refs})``; malformed ones are tallied."""
    groups: dict[str, dict[str, list[_Ref]]] = defaultdict(lambda: defaultdict(list))
    files: dict[str, list[_Ref]] = defaultdict(list)
    for i, r in enumerate(refs):
        if r is None:
            continue
        try:
            source, sensor, offset, t_ns = _parse_ref(r)
        except ValueError as err:
            tally.asked["(reference)", ""] += 1
            tally.fail("(reference)", "", "missing", str(err))
            continue
        if offset < 0:
            files[sensor].append(_Ref(i, -1, t_ns, source))
            tally.asked[_file_place(source), sensor] += 1
        else:
            groups[source][sensor].append(_Ref(i, offset, t_ns))
            tally.asked[source, sensor] += 1
    return groups, files


# --------------------------------------------------------------------------- logs


def _read_source(source: str, sensors: Mapping[str, list[_Ref]],
                 out: list[np.ndarray | None], tally: _Tally) -> None:
    """Every requested frame of one log, the log opened once."""
    try:
        src = open_source(source)
    except Exception as err:  # SourceError, or a library's own error on a damaged file
        why = str(err) if isinstance(err, SourceError) else _unreadable_source(err)
        for sensor, items in sensors.items():
            tally.fail(source, sensor, "missing", why, len(items))
        return
    try:
        for sensor, items in sensors.items():
            _read_topic(src, source, sensor, items, out, tally)
    finally:
        src.close()


def _read_topic(src: FrameSource, source: str, sensor: str, items: list[_Ref],
                out: list[np.ndarray | None], tally: _Tally) -> None:
    by_index: dict[int, list[_Ref]] = defaultdict(list)
    for it in items:
        by_index[it.offset].append(it)
    done: set[int] = set()
    try:
        for raw in src.fetch(sensor, by_index):
            done.add(raw.index)
            _decode_one(raw, by_index[raw.index], source, sensor, out, tally)
    except TopicMissing:
        tally.fail(source, sensor, "missing", "the topic is not in the log", len(items))
        return
    except Exception as err:  # the log is damaged past what its reader recovers from
        why = str(err) if isinstance(err, SourceError) else _unreadable_source(err)
        tally.fail(source, sensor, "missing", why, sum(
            len(v) for k, v in by_index.items() if k not in done))
        return
    total = src.totals.get(sensor, 0)
    damage = src.damage.get(sensor)
    for index, refs in by_index.items():
        if index in done:
            continue
        why = (f"message index past the topic's {total} messages"
               + (f" ({damage})" if damage else "") if index >= total
               else "message not found at its index")
        tally.fail(source, sensor, "missing", why, len(refs))


def _unreadable_source(err: BaseException) -> str:
    return f"the log cannot be read ({type(err).__name__}: {one_line(err, limit=200)})"


def _message(raw: RawFrame) -> ImageMsg:
    """The camera fields of one fetched message (CorruptFrame / UnknownEncoding if none)."""
    if raw.error is not None:
        raise CorruptFrame(raw.error)
    if raw.ctype not in FRAME_TYPES:
        raise UnknownEncoding(f"message type {raw.ctype or 'unknown'!r} is no camera image")
    if raw.encoding in ("cdr", "ros1"):
        return parse_ros_image(raw.payload, raw.ctype, cdr=raw.encoding == "cdr")
    if raw.decode is None:
        raise UnknownEncoding(f"message encoding {raw.encoding!r}")
    try:
        msg = raw.decode(bytes(raw.payload))
    except UnknownEncoding:
        raise
    except Exception as err:  # any decoder's error: the message does not decode
        raise CorruptFrame(f"{raw.encoding} message does not decode ({type(err).__name__})"
                           ) from None
    return image_from_object(raw.ctype, msg)


def _decode_one(raw: RawFrame, refs: list[_Ref], source: str, sensor: str,
                out: list[np.ndarray | None], tally: _Tally) -> None:
    """One fetched message to pixels, given to every reference of it (or counted as lost)."""
    try:
        msg = _message(raw)
        stamps = {raw.log_time, msg.stamp_ns}
        bad = [r for r in refs if r.t_ns is not None and r.t_ns not in stamps]
        if bad:
            tally.fail(source, sensor, "mismatch",
                       f"message {raw.index} is stamped {msg.stamp_ns} / logged "
                       f"{raw.log_time}, not at the referenced time (a different log?)", len(bad))
            refs = [r for r in refs if r not in bad]
            if not refs:
                return
        px = to_rgb(msg)
    except UnknownEncoding as err:
        tally.fail(source, sensor, "unknown_encoding", str(err), len(refs))
        return
    except (CorruptFrame, ValueError) as err:
        tally.fail(source, sensor, "corrupt", str(err), len(refs))
        return
    for r in refs:
        out[r.i] = px


# --------------------------------------------------------------------------- image files


def _file_place(source: str) -> str:
    return str(Path(source).parent)


def _read_files(sensor: str, items: list[_Ref], out: list[np.ndarray | None],
                tally: _Tally) -> None:
    """Image files (``offset`` -1), each read whole; failures grouped by folder."""
    for it in items:
        path = it.path
        place = _file_place(path)
        try:
            data = Path(path).read_bytes()
        except OSError as err:
            tally.fail(place, sensor, "missing", f"{Path(path).name}: "
                                                 f"{err.strerror or type(err).__name__}")
            continue
        try:
            out[it.i] = decode_image(data)
        except ValueError as err:
            tally.fail(place, sensor, "corrupt", f"{Path(path).name}: {err}")
