"""GNSS fixes to local ENU metres, with yaw from the direction of motion."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["fixes_to_enu"]


def fixes_to_enu(
    lat: np.ndarray, lon: np.ndarray, alt: np.ndarray, min_move_m: float = 0.5
) -> dict[str, Any]:
    """Local ENU metres at the first fix, and yaw from the direction of motion.

    Yaw is the heading from the last fix where it was set to the first one more than
    ``min_move_m`` away; in between it is carried forward (and backwards before the first move).
    """
    import pymap3d

    lat0, lon0, alt0 = float(lat[0]), float(lon[0]), float(alt[0])
    e, n, u = pymap3d.geodetic2enu(lat, lon, alt, lat0, lon0, alt0)
    e, n, u = (np.asarray(a, dtype=np.float64) for a in (e, n, u))
    yaw = np.full(len(e), np.nan)
    ai = 0
    for i in range(1, len(e)):
        de, dn = e[i] - e[ai], n[i] - n[ai]
        if de * de + dn * dn > min_move_m * min_move_m:
            yaw[i] = math.atan2(dn, de)
            ai = i
    measured = int(np.isfinite(yaw).sum())
    if measured:
        idx = np.where(np.isfinite(yaw), np.arange(len(yaw)), 0)
        np.maximum.accumulate(idx, out=idx)
        first = int(np.flatnonzero(np.isfinite(yaw))[0])
        yaw = yaw[idx]
        yaw[:first] = yaw[first]
    return {"x": e, "y": n, "z": u, "yaw": yaw, "origin": (lat0, lon0, alt0),
            "yaw_measured": measured, "yaw_carried": len(e) - measured}
