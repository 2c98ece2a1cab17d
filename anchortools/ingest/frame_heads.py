"""Header stamp and format of many CDR camera messages at once, from their first bytes."""

from __future__ import annotations

import numpy as np

from anchortools.ingest import cdr_fast

__all__ = ["HEAD", "frame_heads"]

HEAD = 256  # bytes of each camera message read: header stamp, frame id, format


def _u4(mat: np.ndarray, col: np.ndarray) -> np.ndarray:
    """Little-endian uint32 at byte ``col`` of each row (``col`` clipped into the row)."""
    c = np.clip(col, 0, mat.shape[1] - 4)[:, None] + np.arange(4)
    b = np.take_along_axis(mat, c, axis=1).astype(np.int64)
    return b[:, 0] | (b[:, 1] << 8) | (b[:, 2] << 16) | (b[:, 3] << 24)


def frame_heads(heads: np.ndarray, lengths: np.ndarray, canonical_type: str
                ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Vectorised :func:`cdr_fast.peek_image` over the first bytes of many CDR messages.

    ``heads``: ``(n, H)`` uint8, each message's first ``min(H, length)`` bytes; ``lengths``:
    the whole sizes. Returns ``(ok, stamp_ns, formats)``: ``ok`` is False for a message this
    cannot vouch for (big endian, too short, format string not inside its head), to be peeked
    from its whole blob; ``stamp_ns`` and ``formats`` are meaningful where ``ok``.
    """
    n, width = heads.shape
    avail = np.minimum(np.asarray(lengths, np.int64), width)
    ok = (avail >= 16) & (heads[:, 0] == 0) & (heads[:, 1] == 1)
    sec = _u4(heads, np.full(n, 4))
    sec = np.where(sec >= 2**31, sec - 2**32, sec)  # int32
    nsec = _u4(heads, np.full(n, 8))
    pos = 12 + _u4(heads, np.full(n, 12))  # after the frame id, relative to the CDR body
    if canonical_type.endswith("/Image"):
        pos = ((pos + 3) & ~3) + 8  # height, width
    at = ((pos + 3) & ~3) + 4  # the format's length, absolute
    ok &= at + 4 <= avail
    m = _u4(heads, at)
    ok &= m <= cdr_fast._MAX_STRING
    flen = np.maximum(m - 1, 0)
    ok &= at + 4 + flen <= avail
    flen = np.where(ok, flen, 0)
    wmax = int(flen.max()) if n else 0
    cols = np.arange(wmax)
    mask = cols[None, :] < flen[:, None]
    idx = np.where(mask, (at + 4)[:, None] + cols[None, :], 0)
    key = np.zeros((n, wmax + 2), dtype=np.uint8)
    key[:, :wmax] = np.where(mask, np.take_along_axis(heads, np.clip(idx, 0, width - 1), 1), 0)
    key[:, wmax] = flen & 0xFF
    key[:, wmax + 1] = flen >> 8
    uniq, inv = np.unique(key.view(np.dtype((np.void, wmax + 2)))[:, 0], return_inverse=True)
    names = []
    for u in uniq:
        row = np.frombuffer(u.tobytes(), dtype=np.uint8)
        k = int(row[wmax]) | (int(row[wmax + 1]) << 8)
        names.append(bytes(row[:k]).decode("utf-8", "replace"))
    fmts = [names[i] for i in inv.ravel().tolist()]
    return ok, sec * 1_000_000_000 + nsec, fmts
