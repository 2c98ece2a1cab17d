"""``drive``: trained runs and reference drivers on the same episodes; the report folder.

:func:`drive` checks the runs (trajectory spec against the simulator's rate, held-out seeds),
plans the episodes, drives every driver on every episode (``workers`` processes or any
``concurrent.futures.Executor``; one driver x episode per task, :func:`~anchortools.drive.
episode.drive_episode`), and writes ``REPORT/`` atomically: ``metrics.json``, ``summary.md``,
``episodes.parquet``, ``manifest.json`` (kind ``drive``), with ``--record`` the episodes as
ROS2 MCAP under ``episodes/`` and with ``--video N`` the first N episodes under ``videos/``.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path
from typing import Any

from anchortools.drive.episode import LOG_HZ, SIM_HZ, Task, drive_episode, plan_drive_episodes
from anchortools.drive.planners import REFERENCES, DriverSpec, check_run_spec, training_seeds
from anchortools.drive.report import PROTOCOLS, aggregate, write_report
from anchortools.drive.scoring import COMFORT, ENDS_ROUTE, PENALTIES
from anchortools.errors import InputError
from anchortools.schema import FORMAT_VERSION
from anchortools.store import OutputDir, write_manifest

__all__ = ["PLANNERS", "drive", "resolve_drivers"]

#: ``--planner`` values.
PLANNERS = ("run", *REFERENCES)
#: Every report carries these references.
ALWAYS = ("expert", "constant-velocity")


def resolve_drivers(runs: Sequence[str | Path], planners: Sequence[str] | None,
                    flow_steps: int | None, device: str, out: Path) -> list[DriverSpec]:
    """The report's drivers, runs first, then the references (expert and constant velocity
    always)."""
    chosen = list(planners) if planners else (["run"] if runs else [])
    bad = [p for p in chosen if p not in PLANNERS]
    if bad:
        raise InputError(out, f"unknown --planner {bad[0]!r} (one of {', '.join(PLANNERS)})")
    if "run" in chosen and not runs:
        raise InputError(out, "--planner run needs at least one RUN folder")
    if runs and "run" not in chosen:
        chosen.insert(0, "run")
    drivers: list[DriverSpec] = []
    names: Counter[str] = Counter()
    for r in runs if "run" in chosen else []:
        base = Path(r).name or "run"
        names[base] += 1
        name = base if names[base] == 1 else f"{base}-{names[base]}"
        drivers.append(DriverSpec(name, "run", str(Path(r).absolute()), flow_steps, device))
    for ref in REFERENCES:
        if ref in chosen or ref in ALWAYS:
            drivers.append(DriverSpec(ref, ref))
    return drivers


def _execute(tasks: list[Task], workers: int,
             executor: Executor | None) -> Iterator[dict[str, Any]]:
    if executor is None and (workers <= 1 or len(tasks) <= 1):
        for t in tasks:
            yield drive_episode(t)
        return
    own = executor is None
    # spawn: the parent has loaded torch (and the runs); forking a process with its thread
    # pools is unsafe
    pool = executor or ProcessPoolExecutor(max_workers=min(workers, len(tasks)),
                                           mp_context=mp.get_context("spawn"))
    try:
        futures = [pool.submit(drive_episode, t) for t in tasks]
        for fut in as_completed(futures):
            yield fut.result()
    finally:
        if own:
            pool.shutdown(wait=True, cancel_futures=True)


def _held_out(drivers: list[DriverSpec], seeds: list[int], allow: bool,
              out: Path) -> tuple[dict[str, Any], list[str]]:
    warnings: list[str] = []
    per_run: dict[str, Any] = {}
    status = "no run driven" if not any(d.kind == "run" for d in drivers) else "yes"
    for d in drivers:
        if d.kind != "run":
            continue
        assert d.run_dir is not None  # a run driver names its run
        train, how = training_seeds(d.run_dir)
        if train is None:
            warnings.append(f"{d.name}: training seeds unknown ({how}); held-out not checked")
            per_run[d.name] = {"checked": False, "how": how, "overlap": []}
            status = "not checked for every run"
            continue
        overlap = sorted(set(seeds) & train)
        per_run[d.name] = {"checked": True, "how": how, "overlap": overlap}
        if overlap and not allow:
            raise InputError(
                d.run_dir,
                f"{len(overlap)} of the {len(seeds)} drive episode seeds are seeds of episodes "
                f"the run's dataset was simulated from (e.g. {overlap[0]}): choose another "
                "--seed, or pass --allow-train-seeds",
            )
        if overlap:
            warnings.append(f"{d.name}: {len(overlap)} episode(s) were in its training data "
                            "(--allow-train-seeds)")
            status = "no: --allow-train-seeds with overlap"
    return {"status": status, "runs": per_run}, warnings


def _camera_warnings(drivers: list[DriverSpec], device: str) -> list[str]:
    """A vision run whose training camera is not found drives with the default camera: say so.

    Raises:
        InputError: a vision run without images in its dataset, or with mixed cameras.
    """
    from anchortools.drive.planners import RunPlanner

    out = []
    for d in drivers:
        if d.kind != "run":
            continue
        assert d.run_dir is not None  # a run driver names its run
        planner = RunPlanner(d.run_dir, d.flow_steps, device)
        if planner.image_spec is not None and planner.camera_how.startswith("the default"):
            out.append(f"{d.name}: the simulated camera of its training logs is unknown; "
                       f"driving with {planner.camera_how}")
    return out


def drive(
    runs: Sequence[str | Path],
    out: str | Path,
    *,
    scenario: str = "all",
    episodes: int = 16,
    seed: int = 1000,
    planners: Sequence[str] | None = None,
    plan_hz: int = 10,
    flow_steps: int | None = 2,
    workers: int = 1,
    record: bool = False,
    video: int = 0,
    device: str = "cpu",
    overwrite: bool = False,
    allow_train_seeds: bool = False,
    progress: bool = True,
    executor: Executor | None = None,
    time_limit_s: float | None = None,
) -> dict[str, Any]:
    """Drive ``runs`` and the reference drivers on the same episodes; write the report.

    Args:
        runs: trained run folders (``train``'s output).
        out: the report folder (written atomically).
        scenario: ``all``, a scenario name or an ability name (e.g. ``Give_Way``).
        episodes: episodes per driver; episode i's seed derives from ``(seed, i)``.
        seed: the episodes' seed.
        planners: drivers: ``run`` and any of ``expert``, ``idm``, ``constant-velocity``
            (expert and constant velocity are always driven).
        plan_hz: replanning rate of a run (divides the 10 Hz log rate).
        flow_steps: Euler steps of a run's flow decoder.
        workers: processes (one driver x episode each).
        record: write every episode as a ROS2 MCAP under ``episodes/``.
        video: render the first ``video`` episodes of every driver under ``videos/``.
        device: torch device of the runs.
        overwrite: replace an existing report folder.
        allow_train_seeds: drive episodes whose seeds a run was trained on.
        progress: a progress bar on stderr (lines off a terminal, :mod:`anchortools.progress`).
        executor: run the tasks on this executor (e.g. Dask's ``Client.get_executor()``).
        time_limit_s: override every episode's time limit (short test episodes).

    Returns:
        The metrics (also ``metrics.json``), with ``warnings``.

    Raises:
        InputError: bad parameters or runs, seeds that overlap training data, an existing
            report, or the simulator (the ``sim`` extra) missing.
    """
    out = Path(out)
    if episodes < 1:
        raise InputError(out, f"episodes must be at least 1, got {episodes}")
    if workers < 1:
        raise InputError(out, f"workers must be at least 1, got {workers}")
    if plan_hz < 1 or LOG_HZ % plan_hz:
        raise InputError(out, f"--plan-hz {plan_hz} must divide the {LOG_HZ} Hz log rate")
    if flow_steps is not None and flow_steps < 1:
        raise InputError(out, f"--flow-steps must be >= 1, got {flow_steps}")
    if video < 0:
        raise InputError(out, f"--video must be >= 0, got {video}")
    from anchortools.sim.pipeline import SimDependencyError, require_simulator

    try:
        versions = require_simulator()
    except SimDependencyError as err:
        raise InputError(out, str(err).replace("simulate needs", "drive needs")) from None
    # refuse a bad -o before any work
    OutputDir(out, overwrite=overwrite, inputs=list(runs), kind="drive")
    drivers = resolve_drivers(runs, planners, flow_steps, device, out)
    for d in drivers:
        if d.kind == "run":
            assert d.run_dir is not None  # a run driver names its run
            check_run_spec(d.run_dir, SIM_HZ)
            from anchortools.drive.planners import _load

            _load(d.run_dir, device)  # a broken run fails here, in one line
    try:
        eps = plan_drive_episodes(scenario, episodes, seed)
    except ValueError as err:
        raise InputError(out, str(err)) from None
    seeds = [e.seed for e in eps]
    held, warnings = _held_out(drivers, seeds, allow_train_seeds, out)
    warnings += _camera_warnings(drivers, device)
    from anchortools.progress import progress_bar

    t_start = time.perf_counter()
    with OutputDir(out, overwrite=overwrite, inputs=list(runs), kind="drive") as tmp:
        rec_dir = tmp / "episodes" if record else None
        vid_dir = tmp / "videos" if video else None
        for sub in (rec_dir, vid_dir):
            if sub is not None:
                sub.mkdir()
        tasks = [Task(drv, ep, plan_hz, str(rec_dir) if rec_dir else None,
                      str(vid_dir) if vid_dir and ep.index < video else None,
                      time_limit_s=time_limit_s)
                 for drv in drivers for ep in eps]
        bar = progress_bar(total=len(tasks), desc="drive", unit="episode", enabled=progress)
        results = []
        for r in _execute(tasks, workers, executor):
            results.append(r)
            bar.update(1)
        bar.close()
        order = {d.name: i for i, d in enumerate(drivers)}
        results.sort(key=lambda r: (order[r["driver"]], r["index"]))
        wall = time.perf_counter() - t_start
        metrics = {
            "format_version": FORMAT_VERSION,
            "scenario": scenario,
            "seed": int(seed),
            "episodes": len(eps),
            "scenarios": dict(Counter(e.scenario for e in eps)),
            "seeds": seeds,
            "episode_list": [asdict(e) for e in eps],
            "held_out": held,
            "sim_hz": SIM_HZ,
            "log_hz": LOG_HZ,
            "plan_hz": plan_hz,
            "flow_steps": flow_steps,
            "device": device,
            "drivers": aggregate(results),
            "runs": {d.name: d.run_dir for d in drivers if d.kind == "run"},
            "penalties": dict(PENALTIES),
            "ends_route": list(ENDS_ROUTE),
            "comfort_bounds": {k: list(v) for k, v in COMFORT.items()},
            "protocols": PROTOCOLS,
            "wall_s": wall,
        }
        write_report(tmp, metrics, results)
        write_manifest(
            tmp, "drive",
            parameters={"scenario": scenario, "episodes": episodes, "seed": seed,
                        "planners": [d.name for d in drivers], "plan_hz": plan_hz,
                        "flow_steps": flow_steps, "workers": workers, "record": record,
                        "video": video, "device": device,
                        "allow_train_seeds": allow_train_seeds},
            inputs={"runs": metrics["runs"]},
            simulator=versions,
            counts={"drivers": len(drivers), "episodes": len(eps), "tasks": len(tasks)},
            warnings=warnings,
        )
    metrics["warnings"] = warnings
    return metrics
