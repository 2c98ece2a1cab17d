"""Assign whole logs to the train / val / test splits (never samples).

The logs are shuffled with the seed, then each log in turn goes to the split whose share of
samples lags its target fraction the most (``target * samples_so_far - assigned``). With at
least as many logs as non-empty fractions, a split that would stay empty takes the smallest log
of the split with the most logs, so every split with a positive fraction gets a log. With fewer
logs than that, the logs go to train first, then val, then test, and the empty splits are
reported as warnings.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

__all__ = ["SPLITS", "assign_splits", "parse_split"]

SPLITS: tuple[str, ...] = ("train", "val", "test")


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


def assign_splits(
    log_counts: Mapping[str, int], fractions: Sequence[float], seed: int = 0
) -> tuple[dict[str, str], list[str]]:
    """Map each log id to a split name; also return warnings (empty splits).

    Args:
        log_counts: samples per log.
        fractions: target share of samples of (train, val, test).
        seed: shuffles the logs.
    """
    logs = sorted(log_counts)
    frac = np.asarray(fractions, np.float64)
    rng = np.random.default_rng(seed)
    order = [logs[i] for i in rng.permutation(len(logs))]
    assigned: dict[str, str] = {}
    wanted = [i for i in range(3) if frac[i] > 0]
    if len(logs) < len(wanted):
        for log, i in zip(order, wanted, strict=False):
            assigned[log] = SPLITS[i]
    else:
        got = np.zeros(3)
        total = 0.0
        for log in order:
            n = float(max(log_counts[log], 1))
            total += n
            deficit = np.where(frac > 0, frac * total - got, -np.inf)
            i = int(np.argmax(deficit))
            assigned[log] = SPLITS[i]
            got[i] += n
        members = {s: [g for g in order if assigned[g] == s] for s in SPLITS}
        for i in wanted:
            s = SPLITS[i]
            if members[s]:
                continue
            donor = max(SPLITS, key=lambda d: (len(members[d]), -SPLITS.index(d)))
            if len(members[donor]) < 2:
                break
            small = min(members[donor], key=lambda g: (log_counts[g], g))
            members[donor].remove(small)
            members[s].append(small)
            assigned[small] = s
    warnings = []
    for i, s in enumerate(SPLITS):
        if frac[i] > 0 and s not in assigned.values():
            warnings.append(
                f"split {s!r} is empty: {len(logs)} log(s) for {len(wanted)} non-empty splits "
                "(splits are by log, never by sample)"
            )
    return assigned, warnings
