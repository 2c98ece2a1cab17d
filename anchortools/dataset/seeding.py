"""Per-sample random draws that depend only on ``(seed, sample_id, stream)``.

Every random choice of the dataset (row kind, phrasing, dream instruction, parameters) is a
draw from :func:`uniform` keyed by the sample, so a row does not change when the store is read
in another order or in other chunks.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import numpy as np

__all__ = ["choice", "sample_keys", "uniform"]

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def _splitmix(z: np.ndarray) -> np.ndarray:
    z = z.copy()
    z ^= z >> np.uint64(30)
    z *= _M1
    z ^= z >> np.uint64(27)
    z *= _M2
    z ^= z >> np.uint64(31)
    return z


def sample_keys(sample_ids: Sequence[str] | np.ndarray, seed: int) -> np.ndarray:
    """``(N,) uint64`` keys from the sample ids (CRC-32 and Adler-32) and the seed."""
    ids = [str(s).encode() for s in sample_ids]
    hi = np.fromiter((zlib.crc32(b) for b in ids), dtype=np.uint64, count=len(ids))
    lo = np.fromiter((zlib.adler32(b) for b in ids), dtype=np.uint64, count=len(ids))
    with np.errstate(over="ignore"):
        base = (hi << np.uint64(32)) ^ lo
        return _splitmix(base ^ _splitmix(np.full(len(ids), seed, dtype=np.uint64) + _GOLDEN))


def uniform(keys: np.ndarray, stream: int) -> np.ndarray:
    """``(N,)`` float64 uniform in ``[0, 1)``: one independent draw per key for each ``stream``."""
    with np.errstate(over="ignore"):
        z = _splitmix(keys + _GOLDEN * np.uint64(stream + 1))
    return (z >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def choice(keys: np.ndarray, stream: int, n: int | np.ndarray) -> np.ndarray:
    """``(N,) int64`` uniform index in ``[0, n)`` (``n`` may differ per key)."""
    u = uniform(keys, stream)
    return np.minimum((u * np.asarray(n)).astype(np.int64), np.asarray(n) - 1)
