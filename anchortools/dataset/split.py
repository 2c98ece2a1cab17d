"""The dataset's split: the sample store's, decided by ``normalize`` (never re-drawn here).

``make-dataset`` writes each log's rows to the split the sample store's manifest gives it
(``split.logs``; see :mod:`anchortools.normalize.split`), so the dataset, the codebook and the
residual statistics agree on which logs are held out. A sample store written before splits
were assigned in ``normalize`` gets the same assignment computed here from its log ids (default
fractions and seed, no strata), with a warning.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from anchortools.errors import InputError
from anchortools.normalize.split import (
    DEFAULT_FRACTIONS,
    SPLITS,
    assign_log_splits,
    parse_split,
)

__all__ = ["SPLITS", "parse_split", "sample_store_split"]


def sample_store_split(
    samples_dir: str | Path, manifest: Mapping[str, Any], log_ids: Iterable[str]
) -> tuple[dict[str, str], dict[str, Any], list[str]]:
    """``({log_id: split}, split record, warnings)`` of a sample store's logs.

    Raises:
        InputError: a log of the store has no split, or a split name is unknown.
    """
    logs = sorted(set(log_ids))
    split = manifest.get("split")
    where = Path(samples_dir) / "manifest.json"
    if not isinstance(split, Mapping) or not isinstance(split.get("logs"), Mapping):
        assignment, warnings = assign_log_splits(logs, DEFAULT_FRACTIONS, 0)
        record = {"source": "computed (the sample store records no split)",
                  "fractions": dict(zip(SPLITS, DEFAULT_FRACTIONS, strict=True)), "seed": 0}
        return assignment, record, [
            f"{samples_dir} records no split (made before normalize assigned one): split "
            "computed from its log ids; rerun normalize so the codebook fit and the dataset "
            "share one", *warnings]
    given = {str(k): str(v) for k, v in split["logs"].items()}
    missing = [lid for lid in logs if lid not in given]
    if missing:
        raise InputError(where, f"split.logs has no entry for log(s) {missing[:5]}")
    bad = sorted({v for v in given.values() if v not in SPLITS})
    if bad:
        raise InputError(where, f"split.logs has unknown split name(s) {bad}")
    record = {"source": "sample store", "fractions": split.get("fractions"),
              "seed": split.get("seed"), "stratify_by": split.get("stratify_by")}
    return {lid: given[lid] for lid in logs}, record, []
