"""What a simulated corpus holds, counted on normalize's windows: per command, per maneuver of
the window's own future (the codebook's labelling rules, :mod:`anchortools.anchors.labels`), per
scenario and, where the sample store has one, per split.

The scenario of a window is read from its log id, which ``simulate`` names
``{scenario}_seed{run_seed}_{index}``. Needs no simulator.
"""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from anchortools.anchors.labels import LABELS, label_anchor
from anchortools.normalize.spec import TrajectorySpec
from anchortools.schema import xy_numpy
from anchortools.store import read_manifest, read_table

__all__ = ["COMMAND_NAMES", "scenario_of", "window_census"]

#: normalize's command codes.
COMMAND_NAMES = {1: "left", 2: "right", 3: "straight", 4: "follow", 5: "lane_change_left",
                 6: "lane_change_right"}

_LOG_ID = re.compile(r"^(?P<scenario>.+)_seed-?\d+_\d+$")


def scenario_of(log_id: str) -> str:
    """The scenario a simulated log id names (``"other"`` for a log ``simulate`` did not
    write)."""
    m = _LOG_ID.match(log_id)
    return m.group("scenario") if m else "other"


def _count(values: Any, names: dict | None = None) -> dict[str, int]:
    c = Counter(values)
    if names is not None:
        return {names.get(k, str(k)): int(c.get(k, 0)) for k in names}
    return {str(k): int(v) for k, v in sorted(c.items())}


def window_census(samples: str | Path) -> dict[str, Any]:
    """Windows of a sample store counted by command, maneuver, scenario (and split).

    Returns ``{"windows", "commands", "maneuvers", "scenarios": {name: {"windows",
    "commands", "maneuvers"}}, "splits": {split: {...}}}`` (``splits`` only when the store has
    a ``split`` column); every command and maneuver name is present, with 0 where none.
    """
    man = read_manifest(samples, kind="samples")
    spec = TrajectorySpec.from_dict(man["spec"])
    table = read_table(samples, "samples")
    cols = ["log_id", "command", "future"] + (["split"] if "split" in table.column_names else [])
    t = table.select(cols)
    future = xy_numpy(t.column("future")).astype(np.float64)
    labels = np.array([label_anchor(f, spec.dt) for f in future], dtype=object)
    commands = np.asarray(t.column("command"), dtype=np.int64)
    scen = np.array([scenario_of(x) for x in t.column("log_id").to_pylist()], dtype=object)
    label_names = {lab: lab for lab in LABELS}

    def block(mask: np.ndarray) -> dict[str, Any]:
        return {"windows": int(mask.sum()),
                "commands": _count(commands[mask].tolist(), COMMAND_NAMES),
                "maneuvers": _count(labels[mask].tolist(), label_names)}

    everything = np.ones(t.num_rows, bool)
    out: dict[str, Any] = block(everything)
    out["scenarios"] = {s: block(scen == s) for s in sorted(set(scen.tolist()))}
    if "split" in cols:
        split = np.array(t.column("split").to_pylist(), dtype=object)
        out["splits"] = {s: block(split == s) for s in sorted(set(split.tolist()))}
    return out
