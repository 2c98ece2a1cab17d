"""What a simulated corpus holds: windows per command and per maneuver, by scenario (Markdown).

Run: ``python benchmarks/sim_corpus.py SAMPLES [SIM]`` on a sample store made from simulated
logs (``simulate -> ingest -> normalize``); with the ``simulate`` folder ``SIM`` it also prints
episodes written / dropped per scenario and the simulation's wall time. docs/simulate.md's
corpus tables are this script's output.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from anchortools.anchors.labels import LABELS
from anchortools.sim.census import COMMAND_NAMES, window_census


def _table(census: dict, key: str, names: list[str]) -> str:
    head = "| scenario | windows | " + " | ".join(names) + " |"
    rule = "| --- " * (len(names) + 2) + "|"
    rows = [head, rule]
    for scen, block in [*census["scenarios"].items(), ("**all**", census)]:
        vals = " | ".join(str(block[key][n]) for n in names)
        rows.append(f"| {scen} | {block['windows']} | {vals} |")
    return "\n".join(rows)


def main(samples: str, sim: str | None = None) -> None:
    census = window_census(samples)
    print(_table(census, "commands", list(COMMAND_NAMES.values())))
    print()
    print(_table(census, "maneuvers", list(LABELS)))
    if "splits" in census:
        print()
        print({s: b["windows"] for s, b in census["splits"].items()})
    if sim:
        man = json.loads((Path(sim) / "manifest.json").read_text())
        print()
        print("episodes:", man["counts"], "speed:", man["speed"])
        for name, s in man["scenarios"].items():
            print(f"  {name}: {s['written']} written, {s['dropped']} dropped")


if __name__ == "__main__":
    main(*sys.argv[1:3])
