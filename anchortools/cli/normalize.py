"""``anchortools normalize``: a log store to a sample store (thin wrapper of the library)."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Any

import typer

from anchortools.cli.common import Overwrite, emit, fail, guarded
from anchortools.defaults import DEFAULT_SPLIT


class Preset(str, Enum):
    simlingo = "simlingo"
    navsim = "navsim"


class Smooth(str, Enum):
    none = "none"
    savgol = "savgol"


class PathShort(str, Enum):
    pad = "pad"
    drop = "drop"


def _human(m: dict[str, Any], out: Path) -> str:
    c = m["counts"]
    dropped = ", ".join(f"{k} {v}" for k, v in c["dropped"].items() if v) or "none"
    ns = c.get("nav_source", {})
    sp = m.get("split", {}).get("counts", {})
    return (
        f"{c['samples']} samples from {c['windows']} windows of {c['logs']} log(s) -> {out}\n"
        f"dropped: {dropped}\n"
        f"nav inputs: {ns.get('route', 0)} from the route, {ns.get('driven', 0)} from the driven "
        f"path; split by log: {sp.get('train', 0)} train, {sp.get('val', 0)} val, "
        f"{sp.get('test', 0)} test"
    )


def register(app: typer.Typer) -> None:
    """Add the ``normalize`` command to the root app."""

    @app.command("normalize")
    def normalize_cmd(
        logs: Annotated[Path, typer.Argument(help="Log store folder (from `anchortools ingest`).")],
        output: Annotated[Path, typer.Option("-o", "--output", "--out",
                                          help="Sample store folder to write.")],
        preset: Annotated[
            Preset, typer.Option(help="Starting spec: 10 x 0.25 s or 8 x 0.5 s.")
        ] = Preset.simlingo,
        steps: Annotated[int | None, typer.Option(help="Future waypoints T.")] = None,
        dt: Annotated[float | None, typer.Option(help="Seconds between waypoints.")] = None,
        history_steps: Annotated[int | None, typer.Option(help="Past waypoints H.")] = None,
        path_points: Annotated[int | None, typer.Option(help="Path points P (1 m apart).")] = None,
        path_spacing: Annotated[float | None, typer.Option(help="Path spacing (m).")] = None,
        path_short: Annotated[
            PathShort | None, typer.Option(help="Path longer than the segment: pad or drop.")
        ] = None,
        stride: Annotated[float | None, typer.Option(help="Seconds between sample t0s.")] = None,
        smooth: Annotated[
            Smooth | None, typer.Option(help="Smooth x, y before resampling (default none).")
        ] = None,
        savgol_window: Annotated[
            float | None, typer.Option(help="Savitzky-Golay window (s).")
        ] = None,
        target_min: Annotated[
            float | None, typer.Option(help="Target point min distance (m).")
        ] = None,
        target_max: Annotated[
            float | None, typer.Option(help="Target point max distance (m).")
        ] = None,
        route_spacing: Annotated[
            float | None, typer.Option(help="Spacing of the route nodes (m).")
        ] = None,
        command_distance: Annotated[
            float | None, typer.Option(help="Route length the command is read from (m).")
        ] = None,
        drop_stationary: Annotated[
            bool, typer.Option("--drop-stationary", help="Drop windows that do not move.")
        ] = False,
        stationary: Annotated[
            float | None, typer.Option(help="Stationary threshold (m) for --drop-stationary.")
        ] = None,
        max_speed: Annotated[float | None, typer.Option(help="Implausible speed (m/s).")] = None,
        max_accel: Annotated[
            float | None, typer.Option(help="Implausible acceleration (m/s^2).")
        ] = None,
        route_max_offset: Annotated[
            float | None,
            typer.Option(help="A route farther than this from the ego (m) is not used there."),
        ] = None,
        split: Annotated[
            str,
            typer.Option(help="Fractions of logs for train,val,test (by log, stratified by "
                              "scenario; every later fit uses the train logs)."),
        ] = ",".join(f"{f:g}" for f in DEFAULT_SPLIT),
        split_seed: Annotated[int, typer.Option(help="Seed of the split's log hash.")] = 0,
        workers: Annotated[int, typer.Option(help="Processes (one log per task).")] = 1,
        overwrite: Overwrite = False,
        as_json: Annotated[bool, typer.Option("--json", help="JSON summary on stdout.")] = False,
    ) -> None:
        """Cut ego-frame history/future windows with SimLingo-style nav inputs.

        Example:

        \b
            anchortools normalize out/logs -o out/samples --preset navsim --stride 1.0 --json
        """
        from anchortools.normalize import from_preset, normalize

        try:
            spec = from_preset(
                preset.value,
                steps=steps,
                dt=dt,
                history_steps=history_steps,
                path_points=path_points,
                path_spacing_m=path_spacing,
                path_short=path_short.value if path_short else None,
                stride_s=stride,
                smooth=smooth.value if smooth else None,
                savgol_window_s=savgol_window,
                target_min_m=target_min,
                target_max_m=target_max,
                route_spacing_m=route_spacing,
                command_distance_m=command_distance,
                route_max_offset_m=route_max_offset,
                drop_stationary=drop_stationary or None,
                stationary_m=stationary,
                max_speed=max_speed,
                max_accel=max_accel,
            )
        except ValueError as err:
            raise fail(f"invalid trajectory spec: {err}", as_json=as_json) from None
        from anchortools.normalize.split import parse_split

        try:
            fractions = parse_split(split)
        except ValueError as err:
            raise fail(f"--split: {err}", as_json=as_json) from None
        manifest = guarded(lambda: normalize(logs, output, spec, workers=workers,
                                             overwrite=overwrite, split=fractions,
                                             split_seed=split_seed),
                           as_json=as_json)
        summary = {
            "spec": manifest["spec"],
            "counts": manifest["counts"],
            "warnings": manifest["warnings"],
        }
        emit(summary, as_json, _human(manifest, output), output=output)
