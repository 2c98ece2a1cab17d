"""``normalize``: ego-frame trajectory windows with SimLingo-style nav inputs.

See docs/normalize.md.

A log store in (``poses/log_id=ID``), a sample store out (``samples/log_id=ID``, columns of
:func:`anchortools.schema.samples_schema`). :func:`normalize_log` is the per-log unit of work.
"""

from __future__ import annotations

from anchortools.normalize.pipeline import normalize, normalize_log
from anchortools.normalize.spec import PRESETS, TrajectorySpec, from_preset
from anchortools.normalize.windows import REASONS

__all__ = ["PRESETS", "REASONS", "TrajectorySpec", "from_preset", "normalize", "normalize_log"]
