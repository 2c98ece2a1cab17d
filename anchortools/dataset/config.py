"""``DatasetConfig``: every option of ``make-dataset`` in one typed, frozen value.

:func:`anchortools.dataset.build.make_dataset` takes one (and re-exports it); the CLI builds one
from its flags and takes its defaults from :data:`DEFAULTS`; a dataset's ``info.json`` records
the resolved config under ``config`` (:meth:`DatasetConfig.to_dict`), so
``DatasetConfig.from_dict(info["config"])`` with the input folders its ``manifest.json`` names
builds the same rows again.

What is not here is not an option of the build: the input folders (samples, codebook, log
store), where the output goes, ``--overwrite`` and the progress bar. The split is the sample
store's (``normalize --split``), recorded in ``info.json`` but never chosen here.

This module imports nothing heavy (the CLI reads it before any stage's code is imported): the
recovery-row and image options are imported where they are built.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from anchortools.defaults import (
    DEFAULT_FRAME,
    DEFAULT_GAMMA,
    DEFAULT_MAX_AGENTS,
    DEFAULT_SPEED_LIMIT_KMH,
    DEFAULT_TOP_N,
    EXPORT_FRAMES,
)

if TYPE_CHECKING:
    from anchortools.dataset.augment import ShiftConfig
    from anchortools.dataset.images import ImageOptions

__all__ = [
    "DEFAULTS",
    "DEFAULT_MIX",
    "DEFAULT_ROWS_PER_PART",
    "KINDS",
    "DatasetConfig",
    "mix_weights",
    "parse_mix",
]

KINDS: tuple[str, ...] = ("driving", "commentary", "vqa", "dream")
#: SimLingo's mix: driving data : dream = 0.5 : 0.5; plain / commentary / VQA a third each.
DEFAULT_MIX: dict[str, float] = {
    "driving": 1 / 6,
    "commentary": 1 / 6,
    "vqa": 1 / 6,
    "dream": 1 / 2,
}
#: Rows per Parquet file of a split.
DEFAULT_ROWS_PER_PART = 100_000


def mix_weights(text: str | Mapping[str, float] | None) -> dict[str, float]:
    """``"driving=1,commentary=1,vqa=1,dream=3"`` (or a mapping) -> the weight of every kind of
    :data:`KINDS`, as given (kinds left out get 0); None -> :data:`DEFAULT_MIX`.

    Raises:
        ValueError: an unknown kind, an entry that is not ``KIND=WEIGHT``, a negative or
            non-finite weight, or a zero total.
    """
    if text is None:
        return dict(DEFAULT_MIX)
    items: dict[str, float] = {}
    if isinstance(text, str):
        for part in filter(None, (p.strip() for p in text.split(","))):
            if "=" not in part:
                raise ValueError(f"mix entry {part!r} is not KIND=WEIGHT")
            k, v = part.split("=", 1)
            try:
                items[k.strip()] = float(v)
            except ValueError:
                raise ValueError(f"mix entry {part!r}: {v.strip()!r} is not a number") from None
    else:
        items = {str(k): float(v) for k, v in text.items()}
    bad = set(items) - set(KINDS)
    if bad:
        raise ValueError(f"unknown kind(s) in mix: {sorted(bad)} (known: {', '.join(KINDS)})")
    if any(not math.isfinite(v) or v < 0 for v in items.values()) or sum(items.values()) <= 0:
        raise ValueError(f"mix weights must be non-negative with a positive sum, got {items}")
    return {k: items.get(k, 0.0) for k in KINDS}


def parse_mix(text: str | Mapping[str, float] | None) -> dict[str, float]:
    """:func:`mix_weights`, normalised to sum 1 (the share of rows of each kind).

    Raises:
        ValueError: as :func:`mix_weights`.
    """
    w = mix_weights(text)
    total = sum(w.values())
    return {k: v / total for k, v in w.items()}


def _positive(value: float) -> bool:
    return math.isfinite(value) and value > 0


@dataclass(frozen=True)
class DatasetConfig:
    """The options of one ``make-dataset`` build (everything but the folders).

    Attributes:
        mix: weight of each kind of :data:`KINDS` (as given; the rows' shares are these
            normalised, :attr:`weights`). A string ``"driving=1,dream=3"`` is accepted and
            parsed; kinds left out get 0.
        seed: every random choice of a row depends only on ``(seed, sample_id)``.
        max_agents: agents per row (nearest first, zero-padded).
        top_n, gamma: soft targets (the paper's N, and its temperature in metres).
        speed_limit_kmh: a dream above this speed is unsafe.
        log_speed_limits_kmh: per-log overrides of ``speed_limit_kmh``.
        rows_per_part: rows per Parquet file.
        frame: export frame of the rows' ego-frame geometry, ``rep103`` (x forward, y left) or
            ``carla`` (y right); see :mod:`anchortools.dataset.frames`.
        augment: recovery rows (``--augment shift``), or None.
        images: camera frames materialised into the rows (``--images``), or None.

    Raises:
        ValueError: a value outside its range (the message names the option).
    """

    mix: Mapping[str, float] = field(default_factory=lambda: dict(DEFAULT_MIX))
    seed: int = 0
    max_agents: int = DEFAULT_MAX_AGENTS
    top_n: int = DEFAULT_TOP_N
    gamma: float = DEFAULT_GAMMA
    speed_limit_kmh: float = DEFAULT_SPEED_LIMIT_KMH
    log_speed_limits_kmh: Mapping[str, float] = field(default_factory=dict)
    rows_per_part: int = DEFAULT_ROWS_PER_PART
    frame: str = DEFAULT_FRAME
    augment: ShiftConfig | None = None
    images: ImageOptions | None = None

    def __post_init__(self) -> None:
        try:
            mix = mix_weights(self.mix)
        except ValueError as err:
            raise ValueError(f"--mix: {err}") from None
        set_ = object.__setattr__  # frozen: the resolved values replace what was given
        set_(self, "mix", mix)
        set_(self, "log_speed_limits_kmh",
             {str(k): float(v) for k, v in self.log_speed_limits_kmh.items()})
        for name in ("seed", "max_agents", "top_n", "rows_per_part"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v:
                raise ValueError(f"{name} must be an integer, got {v!r}")
            set_(self, name, int(v))
        for name in ("gamma", "speed_limit_kmh"):
            set_(self, name, float(getattr(self, name)))
        checks = (
            (self.frame in EXPORT_FRAMES,
             f"unknown --frame {self.frame!r} (one of {', '.join(EXPORT_FRAMES)})"),
            (self.max_agents >= 0, f"max_agents must be >= 0, got {self.max_agents}"),
            (self.top_n >= 1, f"--top-n must be >= 1, got {self.top_n}"),
            (_positive(self.gamma),
             f"--gamma must be a finite number of metres > 0, got {self.gamma}"),
            (_positive(self.speed_limit_kmh),
             f"--speed-limit must be finite and > 0 km/h, got {self.speed_limit_kmh}"),
            (all(_positive(v) for v in self.log_speed_limits_kmh.values()),
             f"log speed limits must be finite and > 0 km/h, got {self.log_speed_limits_kmh}"),
            (self.rows_per_part >= 1, f"rows_per_part must be >= 1, got {self.rows_per_part}"),
        )
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)

    @property
    def weights(self) -> dict[str, float]:
        """The share of rows of each kind (:attr:`mix` normalised to sum 1)."""
        return parse_mix(self.mix)

    def speed_limit_for(self, log: str) -> float:
        """The speed limit of ``log``'s dreams, km/h."""
        return float(self.log_speed_limits_kmh.get(log, self.speed_limit_kmh))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (what ``info.json`` records under ``config``); :meth:`from_dict` inverts
        it exactly."""
        out: dict[str, Any] = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["mix"] = dict(self.mix)
        out["log_speed_limits_kmh"] = dict(self.log_speed_limits_kmh)
        out["augment"] = None if self.augment is None else dataclasses.asdict(self.augment)
        out["images"] = None if self.images is None else self.images.as_dict()
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> DatasetConfig:
        """The config :meth:`to_dict` wrote (keys left out take their defaults).

        Raises:
            ValueError: an unknown key or a bad value.
        """
        known = {f.name for f in dataclasses.fields(cls)}
        bad = set(d) - known
        if bad:
            raise ValueError(f"unknown dataset config key(s) {sorted(bad)} (known: "
                             f"{', '.join(sorted(known))})")
        kw = dict(d)
        if kw.get("augment") is not None:
            from anchortools.dataset.augment import ShiftConfig

            aug = dict(kw["augment"])
            aug.pop("kind", None)  # info.json's ``augment`` record names its kind
            aug.pop("rows", None)
            kw["augment"] = ShiftConfig(**aug)
        if kw.get("images") is not None:
            from anchortools.dataset.images import ImageOptions

            kw["images"] = ImageOptions.from_dict(kw["images"])
        return cls(**kw)


#: The defaults (what ``make-dataset`` does without options; the CLI's defaults).
DEFAULTS = DatasetConfig()
