"""The train / val / test split: decided once, by log, in ``normalize``, before anything is fit.

Every later stage reads it from the sample store (``build-codebook`` and ``residual-stats`` fit
on the train logs, ``make-dataset`` writes each log's rows to its split), so no val or test
log ever shapes the codebook, the residual scales or the training rows.

The assignment is deterministic and depends only on the log ids, their groups, the seed and
the fractions: within each group (the log's scenario where the log store records one, e.g.
``simulate``'s logs; one group for every other log), the logs are ordered by
``sha256(f"{seed}:{log_id}")``; a group of ``n >= 3`` logs gives ``max(1, round(n * f))``
logs to val and to test (for each positive fraction ``f``, train keeping at least one),
taken from the front of that order, so each such group lands in every split. Smaller groups
place each log by its hash alone (``u = hash / 2**64`` against the cumulative fractions).
Fractions are of logs, not of samples.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["SPLITS", "assign_log_splits", "log_hash", "parse_split", "split_counts"]

SPLITS: tuple[str, ...] = ("train", "val", "test")
#: Default fractions of logs for train / val / test.
DEFAULT_FRACTIONS: tuple[float, float, float] = (0.8, 0.1, 0.1)


def parse_split(text: str | Sequence[float]) -> tuple[float, float, float]:
    """``"0.8,0.1,0.1"`` (or a sequence) -> three non-negative fractions that sum to 1.

    Raises:
        ValueError: not three numbers, a negative one, or a zero sum.
    """
    parts = (
        [float(p) for p in text.split(",")] if isinstance(text, str) else [float(p) for p in text]
    )
    if len(parts) != 3 or any(not np.isfinite(p) or p < 0 for p in parts) or sum(parts) <= 0:
        raise ValueError(
            f"split must be three non-negative fractions like 0.8,0.1,0.1, got {text!r}"
        )
    total = sum(parts)
    a, b, c = (p / total for p in parts)
    return a, b, c


def log_hash(log_id: str, seed: int) -> int:
    """The 64-bit hash that orders and places a log: ``sha256(f"{seed}:{log_id}")``."""
    return int.from_bytes(hashlib.sha256(f"{seed}:{log_id}".encode()).digest()[:8], "big")


def assign_log_splits(
    log_ids: Sequence[str],
    fractions: Sequence[float] = DEFAULT_FRACTIONS,
    seed: int = 0,
    groups: Mapping[str, str | None] | None = None,
) -> tuple[dict[str, str], list[str]]:
    """``({log_id: split}, warnings)`` (see the module docstring).

    Args:
        log_ids: the logs.
        fractions: share of logs for train, val, test (normalised to sum 1).
        seed: changes the order of the logs.
        groups: ``{log_id: group}`` to stratify by (missing or ``None``: one common group).
    """
    frac = np.asarray(parse_split(list(fractions)), np.float64)
    groups = groups or {}
    by_group: dict[str, list[str]] = {}
    for lid in sorted(set(log_ids)):
        by_group.setdefault(str(groups.get(lid) or ""), []).append(lid)
    out: dict[str, str] = {}
    warnings: list[str] = []
    cum = np.cumsum(frac)
    for g, logs in sorted(by_group.items()):
        order = sorted(logs, key=lambda lid: (log_hash(lid, seed), lid))
        n = len(order)
        if n >= 3:
            take = [max(1, round(n * f)) if f > 0 else 0 for f in frac[1:]]
            while sum(take) > n - (1 if frac[0] > 0 else 0) and max(take) > 1:
                take[int(np.argmax(take))] -= 1
            n_val, n_test = take
            for i, lid in enumerate(order):
                out[lid] = "val" if i < n_val else "test" if i < n_val + n_test else "train"
        else:
            for lid in order:
                u = log_hash(lid, seed) / 2.0**64
                out[lid] = SPLITS[min(int(np.searchsorted(cum, u, side="right")), 2)]
            if any(f > 0 for f in frac[1:]):
                name = f"group {g!r}" if g else "the logs"
                warnings.append(f"{name}: {n} log(s), too few to put one in every split "
                                "(each placed by its hash)")
    for i, s in enumerate(SPLITS):
        if frac[i] > 0 and s not in out.values():
            warnings.append(f"split {s!r} has no log ({len(out)} log(s); splits are by log)")
    return out, warnings


def split_counts(assignment: Mapping[str, str]) -> dict[str, Any]:
    """Logs per split."""
    return {s: sum(1 for v in assignment.values() if v == s) for s in SPLITS}
