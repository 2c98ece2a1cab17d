"""``make-dataset --images``: each row's camera frame (and its previous ones) materialised into
the row, so training never reopens a log.

Columns (added to the row schema only when images are asked for):

* ``image``: :data:`~anchortools.images.IMAGE_STRUCT` (``struct<bytes, path>``, Hugging Face
  ``datasets``' ``Image`` feature), the row's frame cropped, resized and encoded by
  :func:`anchortools.images.materialise`; a black frame where the row has none and
  ``on_missing="blank"``;
* ``image_missing``: bool, true where that black frame stands in;
* ``history_images``: ``list<struct<bytes, path>>`` of the ``history_frames`` frames before it in
  the camera's own sequence (oldest first), null items before the log's first frame; present only
  when ``history_frames > 0``.

Each distinct frame of a log is decoded once (rows, their recovery rows and the next rows'
history share frames) through :func:`anchortools.ingest.frame_decode.read_frames`.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

from anchortools.defaults import DEFAULT_HISTORY_FRAMES, DEFAULT_ON_MISSING_IMAGE, MISSING_IMAGE
from anchortools.images import IMAGE_FORMATS, IMAGE_STRUCT, ImageSpec, blank, materialise

__all__ = ["MISSING_IMAGE", "FrameShift", "ImageOptions", "ImageStats", "attach_images",
           "image_fields"]


@dataclass(frozen=True)
class ImageOptions:
    """``make-dataset --images`` settings.

    Attributes:
        spec: crop, size and encoding of the stored frames.
        history_frames: previous frames stored with each row (0: only the current one).
        on_missing: ``drop`` the rows whose frame is missing, or store a ``blank`` and flag it.
    """

    spec: ImageSpec = field(default_factory=ImageSpec)
    history_frames: int = DEFAULT_HISTORY_FRAMES
    on_missing: str = DEFAULT_ON_MISSING_IMAGE

    def __post_init__(self) -> None:
        if self.on_missing not in MISSING_IMAGE:
            raise ValueError(f"--on-missing-image must be one of {', '.join(MISSING_IMAGE)}, "
                             f"got {self.on_missing!r}")
        if not 0 <= self.history_frames <= 16:
            raise ValueError(f"--history-frames must be 0 to 16, got {self.history_frames}")
        if self.spec.format not in IMAGE_FORMATS:
            raise ValueError(f"image format must be one of {', '.join(IMAGE_FORMATS)}")
        if not 1 <= self.spec.quality <= 100:
            raise ValueError(f"--image-quality must be 1 to 100, got {self.spec.quality}")

    def as_dict(self) -> dict[str, Any]:
        return {**self.spec.as_dict(), "history_frames": int(self.history_frames),
                "on_missing": self.on_missing}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ImageOptions:
        """The options :meth:`as_dict` wrote (``info.json``'s ``images`` and ``config.images``;
        its counts are ignored)."""
        return cls(spec=ImageSpec.from_dict(d),
                   history_frames=int(d.get("history_frames", DEFAULT_HISTORY_FRAMES)),
                   on_missing=str(d.get("on_missing", DEFAULT_ON_MISSING_IMAGE)))


def image_fields(opts: ImageOptions) -> list[pa.Field]:
    """The row-schema fields ``opts`` adds."""
    w, h = opts.spec.size
    meta = {"size": f"{w}x{h}", "format": opts.spec.format}
    out = [pa.field("image", IMAGE_STRUCT, nullable=False, metadata=meta),
           pa.field("image_missing", pa.bool_(), nullable=False)]
    if opts.history_frames:
        out.append(pa.field("history_images", pa.list_(IMAGE_STRUCT, opts.history_frames),
                            nullable=False, metadata=meta))
    return out


@dataclass
class ImageStats:
    """What ``--images`` did, summed over logs (``info.json["images"]``)."""

    rows: int = 0
    missing: int = 0
    dropped: int = 0
    history_missing: int = 0
    frames_decoded: int = 0
    decode: Counter[str] = field(default_factory=Counter)
    bytes: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {"rows_with_image": self.rows - self.missing, "rows_blank": self.missing,
                "rows_dropped": self.dropped, "history_slots_empty": self.history_missing,
                "frames_decoded": self.frames_decoded, "image_bytes": self.bytes,
                "decode": dict(sorted(self.decode.items()))}


def _key(ref: dict[str, Any]) -> tuple[str, str, int, int]:
    return (str(ref["source"]), str(ref["sensor"]), int(ref["offset"]), int(ref["t_ns"]))


@dataclass(frozen=True)
class FrameShift:
    """Recovery rows' camera shift (:mod:`anchortools.dataset.frame_shift`): per row the new
    ego origin ``delta`` ``(N, 2)`` (forward, left metres in the old ego frame) and turn ``psi``
    ``(N,)``, and the top-down frames' scale and ego pixel."""

    delta: np.ndarray
    psi: np.ndarray
    px_per_m: float
    ego_pixel: tuple[float, float]

    def apply(self, i: int, img: np.ndarray) -> np.ndarray:
        from anchortools.dataset.frame_shift import shift_topdown

        return shift_topdown(img, self.delta[i], float(self.psi[i]), self.px_per_m,
                             self.ego_pixel)


#: Decoded frames by reference key; None where a frame could not be read.
FrameCache = dict[tuple[str, str, int, int], "np.ndarray | None"]


def _decode_all(refs: list[dict[str, Any] | None], stats: ImageStats, warnings: list[str],
                cache: FrameCache) -> FrameCache:
    """Decode each distinct referenced frame that ``cache`` does not hold yet, once (None refs
    skipped), into ``cache``; returns it."""
    from anchortools.ingest.frame_decode import read_frames

    uniq: dict[tuple[str, str, int, int], dict[str, Any]] = {}
    for r in refs:
        if r is not None and _key(r) not in cache:
            uniq.setdefault(_key(r), r)
    if not uniq:
        return cache
    keys = list(uniq)
    got = read_frames([uniq[k] for k in keys])
    warnings.extend(got.warnings)
    stats.decode.update(got.counts)
    cache.update(zip(keys, got.frames, strict=True))
    stats.frames_decoded += sum(img is not None for img in got.frames)
    return cache


def attach_images(
    rows: pa.Table,
    history: list[list[dict[str, Any] | None]] | None,
    opts: ImageOptions,
    stats: ImageStats,
    warnings: list[str],
    shift: FrameShift | None = None,
    cache: FrameCache | None = None,
) -> pa.Table:
    """``rows`` (one log's, with their ``frame_ref``) with the image columns appended; rows
    without a readable frame dropped or blanked as ``opts.on_missing`` says.

    Args:
        rows: the rows, schema without the image fields.
        history: per row, its ``history_frames`` previous refs (oldest first), or None when
            ``history_frames`` is 0.
        opts: the settings.
        stats: updated in place.
        warnings: decode warnings are appended (one line each, with counts).
        shift: recovery rows: every frame of row ``i`` (and its history) is seen from that
            row's shifted ego (``shift.apply``) before it is materialised.
        cache: decoded frames shared by the calls of one log (its rows, then its recovery
            rows, decode each frame once); filled in place.
    """
    refs: list[dict[str, Any] | None] = rows.column("frame_ref").to_pylist()
    hist = history or [[] for _ in refs]
    raw = _decode_all([*refs, *(r for h in hist for r in h)], stats, warnings,
                      {} if cache is None else cache)
    shared: dict[tuple[str, str, int, int], bytes] = {}

    def encoded(i: int, r: dict[str, Any] | None) -> bytes | None:
        """Row ``i``'s frame ``r``, materialised (once per frame unless the row is shifted)."""
        img = raw.get(_key(r)) if r is not None else None
        if img is None or r is None:
            return None
        if shift is not None:
            return materialise(shift.apply(i, img), opts.spec)
        k = _key(r)
        if k not in shared:
            shared[k] = materialise(img, opts.spec)
        return shared[k]

    cur = [encoded(i, r) for i, r in enumerate(refs)]
    missing = np.array([c is None for c in cur], bool)
    keep = ~missing if opts.on_missing == "drop" else np.ones(len(cur), bool)
    stats.dropped += int((missing & ~keep).sum())
    stats.missing += int((missing & keep).sum())
    stats.rows += int(keep.sum())
    blank_bytes = materialise(blank(opts.spec.size), opts.spec)
    idx = np.nonzero(keep)[0]
    data = [c if c is not None else blank_bytes for c in (cur[i] for i in idx)]
    cells = [{"bytes": b, "path": None} for b in data]
    stats.bytes += sum(len(b) for b in data)
    fields = image_fields(opts)
    out = rows.take(pa.array(idx, pa.int64())) if len(idx) < rows.num_rows else rows
    out = out.append_column(fields[0], pa.array(cells, IMAGE_STRUCT))
    out = out.append_column(fields[1], pa.array(missing[idx], pa.bool_()))
    if opts.history_frames:
        items: list[dict[str, Any] | None] = []
        for i in idx:
            for r in hist[i]:
                b = encoded(int(i), r)
                if b is None:
                    stats.history_missing += 1
                items.append(None if b is None else {"bytes": b, "path": None})
        flat = pa.array(items, IMAGE_STRUCT)
        lists = pa.FixedSizeListArray.from_arrays(flat, opts.history_frames)
        out = out.append_column(fields[2], lists)
    return out
