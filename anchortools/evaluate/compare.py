"""Compare trained variants over seeds: one table from ``eval`` and ``drive`` reports.

Each report names its run; the run's manifest gives the variant (decision, flow and every
other training setting but the seed) and the seed. Per variant the table holds the mean and
standard deviation over seeds of the open-loop metrics on expert and instruction (dream) rows
and of the closed-loop scores, with the baselines of the same rows and episodes beside them
(constant velocity, the runs' own top-1 anchor, the oracle anchor, the expert driver).

Differences are tested paired, over the same rows (open loop) or the same episodes (closed
loop): each unit's value is first averaged over a variant's seeds, then the mean difference
gets a percentile bootstrap interval over units (Efron & Tibshirani), so the table says which
differences are larger than the rows and episodes at this size can tell apart.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np

from anchortools.errors import InputError
from anchortools.evaluate.baselines import constant_velocity
from anchortools.schema import FORMAT_VERSION
from anchortools.store import OutputDir, read_json, write_manifest

__all__ = ["Report", "compare", "load_report", "paired_bootstrap", "resolve_variant",
           "variant_of"]

#: Training settings that do not make a different variant.
_NOT_VARIANT = {"seed", "device", "stage1_epochs", "stage2_epochs", "stage1_from", "log_every",
                "stage2_cache_mb"}
#: Resolved model settings that the trainer fits or the data fixes, per run: not a variant.
_FITTED = {"flow_center", "flow_scale", "flow_basis", "candidate_temperature", "noise_scale",
           "selection", "num_anchors", "steps", "history_steps", "max_agents",
           "agent_features", "dt", "residual_scale", "full_scale", "hf_path",
           "image_size", "history_frames", "vision_path"}
#: Dataset build parameters that do not make a different variant (a per-seed dataset, the
#: files' sizes).
_NOT_DATA_VARIANT = {"seed", "rows_per_part"}


def _flat_dict(d: dict[str, Any], prefix: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flat_dict(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _dataset_params(run: Path, run_manifest: dict[str, Any]) -> dict[str, Any]:
    """The build parameters of the dataset a run was trained on (its ``manifest.json``,
    ``parameters``), flattened to ``augment.kind``-style keys, or ``{}`` where the dataset
    is no longer where the run says (then the runs are told apart by training settings only).
    A relative path is read from the run folder's parent first, then the working directory."""
    path = ((run_manifest.get("inputs") or {}).get("dataset") or {}).get("path")
    if not path:
        return {}
    cands = [Path(path)] if Path(path).is_absolute() else [run.parent / path, Path(path)]
    for cand in cands:
        try:
            manifest = read_json(cand / "manifest.json", "dataset")
        except InputError:
            continue
        params = {k: v for k, v in (manifest.get("parameters") or {}).items()
                  if k not in _NOT_DATA_VARIANT}
        return _flat_dict(params, "")
    return {}


def _with_resolved_model(train: dict[str, Any], resolved: dict[str, Any]) -> dict[str, Any]:
    """The run's training parameters with its resolved model settings (defaults of the code it
    was trained with, older configs read as trained) under the overrides it was given, so runs
    of the same flags made by code with other defaults are told apart."""
    if not resolved:
        return train
    from anchortools.model.config import ModelConfig

    try:
        full = ModelConfig.from_dict(dict(resolved)).to_dict()
    except ValueError:
        full = dict(resolved)
    model = {k: v for k, v in full.items() if k not in _FITTED}
    return {**train, "model": {**model, **(train.get("model") or {})}}


@dataclass
class Report:
    """One ``eval`` or ``drive`` report of one run."""

    path: Path
    kind: str  # "eval" | "drive"
    run: Path | None  # None: a drive report of the reference drivers only
    variant: str
    seed: int
    metrics: dict[str, Any]
    params: dict[str, Any] = field(default_factory=dict)  # the run's training parameters
    driver: str = "run"  # drive: the run's driver name in metrics.json and episodes.parquet
    rows: dict[str, np.ndarray] = field(default_factory=dict)  # eval: per-row arrays
    episodes: list[dict[str, Any]] = field(default_factory=list)  # drive: the run's episodes


def _flat(train_params: dict[str, Any]) -> dict[str, Any]:
    model = dict(train_params.get("model") or {})
    flat = {k: v for k, v in train_params.items() if k not in _NOT_VARIANT and k != "model"}
    flat.update({k: v for k, v in model.items()
                 if k not in ("decision", "flow") and k not in _FITTED})
    data = flat.pop("data", None) or {}
    flat.update({f"data.{k}": v for k, v in data.items()})
    return flat


def _base_name(train_params: dict[str, Any]) -> str:
    model = train_params.get("model") or {}
    return f"{model.get('decision') or 'ar'} / {model.get('flow') or 'residual'}"


def _model_defaults() -> dict[str, Any]:
    """The code's default of every model setting (what a run given no flag has)."""
    from dataclasses import MISSING, fields

    from anchortools.model.config import ModelConfig

    return {f.name: f.default for f in fields(ModelConfig) if f.default is not MISSING}


def resolve_variant(name: str, variants: Iterable[str]) -> str:
    """The variant among ``variants`` that ``name`` stands for: itself, or where ``name`` is a
    bare ``decision / flow``, the one variant of that decision and flow with settings named
    after it (``none / residual (candidate_sample=12)``); ``name`` when there is none or more
    than one."""
    names = list(variants)
    if name in names:
        return name
    found = [v for v in names if v.startswith(name + " (")]
    return found[0] if len(found) == 1 else name


def variant_of(train_params: dict[str, Any], others: Sequence[dict[str, Any]] = ()) -> str:
    """The variant name of a run from its manifest's ``parameters.train``: decision and flow,
    then the other settings (the seed, device and epoch counts excepted) that tell it apart
    from ``others`` (the training parameters of the runs compared with it): every setting whose
    value differs among the runs of the same decision and flow, and a setting that differs only
    from runs of another decision or flow: a model setting where the run's value is not the
    model's default (so a grid whose decision ``none`` alone sets ``candidate_sample`` names it
    on that row only), any other setting on every run.
    ``data`` in the parameters holds the run's dataset build parameters (``load_report`` adds
    them): a setting there that differs appears as ``data.KEY=VALUE``, e.g.
    ``data.augment.kind=shift``."""
    name = _base_name(train_params)
    mine = _flat(train_params)
    flats = [_flat(o) for o in others]
    same = [f for f, o in zip(flats, others, strict=True) if _base_name(o) == name]
    defaults = _model_defaults()
    keys = sorted({k for f in [mine, *flats] for k in f})

    def named(k: str) -> bool:
        if any(f.get(k) != mine.get(k) for f in same):
            return True
        if not any(f.get(k) != mine.get(k) for f in flats):
            return False
        if k.startswith("data.") or k not in defaults:
            return True
        return mine.get(k) not in (None, defaults[k])  # absent: the default

    differ = [k for k in keys if named(k)]
    extra = [f"{k}={mine.get(k)}" for k in differ if not k.startswith("data.")]
    extra += _data_names(mine, flats, [k for k in differ if k.startswith("data.")])
    return name + (f" ({', '.join(extra)})" if extra else "")


def _data_names(mine: dict[str, Any], flats: list[dict[str, Any]], differ: list[str]
                ) -> list[str]:
    """Name the dataset settings that differ: an option one dataset was built without and
    another with (``augment``, ``images``) reads ``data.augment=none`` against
    ``data.augment=shift`` (its ``kind``, else ``on``), followed by the option's own fields that
    differ among the datasets built with it."""
    out: list[str] = []
    groups: dict[str, list[str]] = {}
    for k in differ:
        groups.setdefault(k.split(".")[1], []).append(k)
    for group, ks in groups.items():
        top = f"data.{group}"
        nested = [k for k in ks if k != top]
        if not nested:  # a plain setting (mix, top_n, ...)
            out.append(f"{top}={mine.get(top)}")
            continue
        if top in mine and mine[top] is None:
            out.append(f"{top}=none")
            continue
        with_it = [f for f in flats if not (top in f and f[top] is None)]
        if any(top in f and f[top] is None for f in flats):
            out.append(f"{top}={mine.get(top + '.kind', 'on')}")
        out += [f"{k}={mine.get(k)}" for k in nested
                if any(f.get(k) != mine.get(k) for f in with_it)]
    return out


def _driver_of(manifest: dict[str, Any]) -> str:
    """The name a drive report gives its one run's driver (the key of ``inputs.runs``)."""
    runs = (manifest.get("inputs") or {}).get("runs") or {}
    return next(iter(runs), "run")


def _run_of(path: Path, manifest: dict[str, Any], kind: str) -> Path | None:
    inputs = manifest.get("inputs") or {}
    if kind == "eval":
        run = (inputs.get("run") or {}).get("path")
    else:
        runs = inputs.get("runs") or {}
        if not runs:
            return None  # the reference drivers only: a source of baselines
        run = next(iter(runs.values()), None) if len(runs) == 1 else None
    if not run:
        raise InputError(path / "manifest.json", "names no single trained run")
    run_path = Path(run)
    if not run_path.is_absolute():
        run_path = (path / run_path).resolve()
    return run_path


def load_report(path: str | Path) -> Report:
    """Read an ``eval`` or ``drive`` report folder and its run's variant and seed.

    Raises:
        InputError: not such a report, a damaged file, or a run that cannot be found.
    """
    path = Path(path)
    manifest = read_json(path / "manifest.json")
    kind = manifest.get("kind")
    if kind not in ("eval", "drive"):
        raise InputError(path / "manifest.json", f"kind is {kind!r}, expected eval or drive")
    run = _run_of(path, manifest, kind)
    run_manifest = {} if run is None else read_json(run / "manifest.json", "run")
    run_params = run_manifest.get("parameters", {})
    params = _with_resolved_model(run_params.get("train", {}), run_params.get("model") or {})
    if run is not None:
        data = _dataset_params(run, run_manifest)
        if data:
            params = {**params, "data": data}
    metrics = read_json(path / "metrics.json", versioned=True)
    rep = Report(path=path, kind=kind, run=run, variant=variant_of(params),
                 seed=int(params.get("seed", 0)), metrics=metrics, params=params)
    if kind == "eval":
        rep.rows = _eval_rows(path, float(metrics["dt"]))
    elif run is not None:
        rep.driver = _driver_of(manifest)
        rep.episodes = _drive_episodes(path, rep.driver)
    return rep


def _eval_rows(path: Path, dt: float) -> dict[str, np.ndarray]:
    f = path / "predictions.npz"
    import zipfile

    if not zipfile.is_zipfile(f):
        raise InputError(f, "not an .npz archive (damaged or missing predictions)")
    try:
        with np.load(f, allow_pickle=False) as z:
            traj, gt = np.asarray(z["trajectory"], np.float64), np.asarray(z["gt"], np.float64)
            speed = np.asarray(z["speed"], np.float64)
            kind = np.asarray(z["kind"]).astype(str)
            sample_id = np.asarray(z["sample_id"]).astype(str)
    except (OSError, ValueError, KeyError) as err:
        raise InputError(f, f"unreadable predictions: {err}") from None
    cv = constant_velocity(speed, gt.shape[1], dt)  # eval's own baseline, per row
    ade = np.linalg.norm(traj - gt, axis=-1).mean(-1)
    from anchortools.evaluate.comfort import comfort_pass

    return {
        "comfort": comfort_pass(traj, dt, "savgol")["all"].astype(np.float64),
        "sample_id": sample_id,
        "expert": kind != "dream",
        "ade": ade,
        "fde": np.linalg.norm(traj[:, -1] - gt[:, -1], axis=-1),
        "cv_ade": np.linalg.norm(cv - gt, axis=-1).mean(-1),
    }


def _drive_episodes(path: Path, driver: str) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    f = path / "episodes.parquet"
    try:
        rows = pq.read_table(f, columns=["driver", "index", "seed", "ds", "success",
                                          "efficiency", "comfort", "ability"]).to_pylist()
    except (OSError, ValueError) as err:
        raise InputError(f, f"unreadable episodes: {err}") from None
    return [r for r in rows if r["driver"] == driver]


def paired_bootstrap(a: np.ndarray, b: np.ndarray, n: int = 2000, seed: int = 0
                     ) -> dict[str, float]:
    """Mean of ``a - b`` over paired units with its 95 % percentile-bootstrap interval and a
    two-sided bootstrap p-value (twice the share of resampled means on the other side of 0)."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    if d.size == 0:
        return {"n": 0, "mean": float("nan"), "lo": float("nan"), "hi": float("nan"),
                "p": float("nan")}
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, d.size, size=(n, d.size))].mean(1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    side = min((means <= 0).mean(), (means >= 0).mean())
    return {"n": int(d.size), "mean": float(d.mean()), "lo": float(lo), "hi": float(hi),
            "p": float(min(1.0, 2 * side))}


def _ms(values: Sequence[float | None]) -> dict[str, float]:
    v = np.asarray([x for x in values if x is not None], np.float64)
    if v.size == 0:
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
            "n": int(v.size)}


def _open_loop(reps: list[Report], method: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for rows in ("expert", "dream"):
        g = [r.metrics["methods"][method]["rows"][rows] for r in reps
             if method in r.metrics["methods"]]
        g = [x for x in g if x.get("n")]
        out[rows] = {
            "n": g[0]["n"] if g else 0,
            "ade": _ms([x["ade"] for x in g]),
            "fde": _ms([x["fde"] for x in g]),
            "min_ade": _ms([x.get("min_ade") for x in g]),
            "comfort": _ms([x["comfort"]["pass_rate"] for x in g]),
        }
    return out


def _pct(v: float | None) -> float | None:
    return None if v is None else 100.0 * float(v)


def _closed_loop(reps: list[Report], driver: str | None = None) -> dict[str, Any]:
    """Closed-loop scores over ``reps`` of ``driver`` (None: each report's own run)."""
    runs = [r.metrics["drivers"][driver or r.driver] for r in reps
            if (driver or r.driver) in r.metrics.get("drivers", {})]
    if not runs:
        return {}
    abilities = sorted({a for x in runs for a in x.get("abilities", {})})
    return {
        "episodes": runs[0]["episodes"],
        "ds": _ms([_pct(x["ds"]["mean"]) for x in runs]),
        "sr": _ms([_pct(x["sr"]["rate"]) for x in runs]),
        "efficiency": _ms([x["efficiency"]["mean"] for x in runs]),
        "comfort": _ms([_pct(x["comfort"]["mean"]) for x in runs]),
        "abilities": {a: _ms([_pct(x["abilities"][a]["rate"]) for x in runs
                              if a in x.get("abilities", {})]) for a in abilities},
        "ends": {e: _ms([float((x.get("ends") or {}).get(e, 0)) for x in runs])
                 for e in sorted({e for x in runs for e in x.get("ends") or {}})},
    }


def _seed_mean(tables: list[dict[Any, float]]) -> dict[Any, float]:
    """Each unit's value averaged over a variant's seeds, on the units every seed has."""
    ids = set.intersection(*(set(t) for t in tables)) if tables else set()
    return {i: float(np.mean([t[i] for t in tables])) for i in sorted(ids)}


def _per_row(reps: list[Report], key: str, expert: bool) -> dict[Any, float]:
    """Per-row ``key`` (rows by ``sample_id``) averaged over a variant's seeds."""
    return _seed_mean([dict(zip(r.rows["sample_id"][r.rows["expert"] == expert].tolist(),
                                r.rows[key][r.rows["expert"] == expert].tolist(), strict=True))
                       for r in reps])


def _by_episode(episodes: list[dict[str, Any]], key: str) -> dict[Any, float]:
    """``key`` per episode (by index and seed)."""
    return {(int(e["index"]), int(e["seed"])): float(e[key]) for e in episodes}


def _per_episode(reps: list[Report], key: str) -> dict[Any, float]:
    """Per-episode ``key`` (episodes by index and seed) averaged over a variant's seeds."""
    return _seed_mean([_by_episode(r.episodes, key) for r in reps])


def _paired(a: dict[Any, float], b: dict[Any, float], n: int, scale: float = 1.0
            ) -> dict[str, float]:
    keys = sorted(set(a) & set(b))
    return paired_bootstrap(scale * np.asarray([a[k] for k in keys]),
                            scale * np.asarray([b[k] for k in keys]), n=n)


def compare(reports: Iterable[str | Path], output: str | Path, *,
            order: Sequence[str] | None = None, bootstrap: int = 2000,
            overwrite: bool = False) -> dict[str, Any]:
    """Group ``eval`` / ``drive`` reports by variant and write ``OUTPUT/metrics.json``,
    ``summary.md`` and ``variants.png``; returns the metrics.

    ``order``: the variants' order in the table and in the adjacent-pair tests (default: as
    first seen); a bare ``decision / flow`` stands for the one variant of it
    (:func:`resolve_variant`). Paired tests use the units (rows, episodes) every seed of both
    variants has.

    Raises:
        InputError: a report that is not one, no reports, or an ``order`` naming an unknown
            variant.
    """
    paths = [Path(p) for p in reports]
    if not paths:
        raise InputError(output, "no reports to compare")
    loaded = [load_report(p) for p in paths]
    reps = [r for r in loaded if r.run is not None]
    for r in reps:  # name each by what sets it apart from the others compared
        r.variant = variant_of(r.params, [o.params for o in reps])
    seen: list[str] = []
    for r in reps:
        if r.variant not in seen:
            seen.append(r.variant)
    if order:
        order = [resolve_variant(v, seen) for v in order]
        unknown = [v for v in order if v not in seen]
        if unknown:
            raise InputError(paths[0], f"--order names unknown variant(s) {unknown}; the "
                                       f"reports hold {seen}")
        seen = [*order, *[v for v in seen if v not in order]]
    by: dict[str, dict[str, list[Report]]] = {v: {"eval": [], "drive": []} for v in seen}
    for r in reps:
        by[r.variant][r.kind].append(r)
    variants: dict[str, Any] = {}
    for v in seen:
        ev, dr = by[v]["eval"], by[v]["drive"]
        entry: dict[str, Any] = {"seeds": sorted({r.seed for r in ev + dr}),
                                 "runs": sorted({str(r.run) for r in ev + dr})}
        if ev:
            entry["open_loop"] = {m: _open_loop(ev, m) for m in
                                  ("model", "top1_anchor", "chosen_anchor")}
            entry["model_minus_cv_expert_ade"] = _paired(
                _per_row(ev, "ade", True), _per_row(ev, "cv_ade", True), bootstrap)
        if dr:
            entry["closed_loop"] = _closed_loop(dr)
        variants[v] = entry
    all_ev = [r for r in reps if r.kind == "eval"]
    all_dr = [r for r in loaded if r.kind == "drive"]
    cv_driven = [r for r in all_dr if "constant-velocity" in r.metrics.get("drivers", {})]
    cv_episodes = _drive_episodes(cv_driven[0].path, "constant-velocity") if cv_driven else []
    if cv_episodes:  # each variant's closed loop against constant velocity, same episodes
        for v in seen:
            if by[v]["drive"]:
                variants[v]["model_minus_cv_closed_loop"] = {
                    key: _paired(_per_episode(by[v]["drive"], key),
                                 _by_episode(cv_episodes, key), bootstrap, scale=100.0)
                    for key in ("ds", "success")}
    baselines: dict[str, Any] = {}
    if all_ev:
        baselines["constant_velocity"] = {"open_loop": _open_loop(all_ev[:1],
                                                                  "constant_velocity")}
        baselines["oracle_anchor"] = {"open_loop": _open_loop(all_ev[:1], "oracle_anchor"),
                                      "upper_bound": True}
    if all_dr:
        for d in ("expert", "constant-velocity", "idm"):
            has = [r for r in all_dr if d in r.metrics.get("drivers", {})]
            cl = _closed_loop(has[:1], d)
            if cl:
                baselines.setdefault(d.replace("-", "_"), {})["closed_loop"] = cl
    tests = []
    for a, b in pairwise(seen):
        t: dict[str, Any] = {"a": a, "b": b}
        ea, eb = by[a]["eval"], by[b]["eval"]
        if ea and eb:
            for expert, name in ((True, "expert_ade"), (False, "dream_ade")):
                t[name] = _paired(_per_row(ea, "ade", expert), _per_row(eb, "ade", expert),
                                  bootstrap)
            t["expert_comfort"] = _paired(_per_row(ea, "comfort", True),
                                          _per_row(eb, "comfort", True), bootstrap, scale=100.0)
        da, db = by[a]["drive"], by[b]["drive"]
        if da and db:
            for key in ("ds", "success"):
                t[key] = _paired(_per_episode(da, key), _per_episode(db, key), bootstrap,
                                 scale=100.0)
        tests.append(t)
    metrics = {"format_version": FORMAT_VERSION, "variants": variants, "baselines": baselines,
               "paired_tests": tests, "bootstrap": bootstrap,
               "reports": [str(p) for p in paths],
               "protocol": (
                   "mean ± std over seeds; paired tests: per row (open loop) or per episode "
                   "(closed loop) the mean over a variant's seeds, difference a - b, 95 % "
                   "percentile bootstrap interval over units and two-sided bootstrap p")}
    with OutputDir(output, overwrite=overwrite, inputs=paths, kind="compare") as tmp:
        (tmp / "metrics.json").write_text(json.dumps(metrics, indent=2, allow_nan=True))
        (tmp / "summary.md").write_text(summary_markdown(metrics))
        _plot(metrics, tmp / "variants.png")
        write_manifest(tmp, "compare",
                       inputs={"reports": [str(p.resolve()) for p in paths]},
                       counts={"variants": len(variants), "reports": len(paths)})
    return metrics


def _f(m: dict[str, float] | None, digits: int = 3) -> str:
    if not m or m.get("n", 0) == 0 or m["mean"] != m["mean"]:
        return "–"
    if m["n"] == 1:
        return f"{m['mean']:.{digits}f}"
    return f"{m['mean']:.{digits}f} ± {m['std']:.{digits}f}"


def _t(t: dict[str, float] | None, digits: int = 3) -> str:
    if not t or not t.get("n"):
        return "–"
    star = " *" if t["lo"] > 0 or t["hi"] < 0 else ""
    return (f"{t['mean']:+.{digits}f} [{t['lo']:+.{digits}f}, {t['hi']:+.{digits}f}]"
            f"{star}")


def summary_markdown(metrics: dict[str, Any]) -> str:
    """The comparison as Markdown: open loop, closed loop, paired tests."""
    lines = ["# Variants compared", "", metrics["protocol"] + ".", "",
             "## Open loop (test split)", "",
             "| method | seeds | expert ADE | expert FDE | expert minADE | expert comfort | "
             "dream ADE | dream FDE |", "|---|---|---|---|---|---|---|---|"]

    def ol_row(name: str, ol: dict[str, Any], seeds: str) -> str:
        e, d = ol["expert"], ol["dream"]
        return (f"| {name} | {seeds} | {_f(e['ade'])} | {_f(e['fde'])} | {_f(e['min_ade'])} | "
                f"{_f(e['comfort'])} | {_f(d['ade'])} | {_f(d['fde'])} |")

    for name, b in metrics["baselines"].items():
        if "open_loop" in b:
            label = name.replace("_", " ") + (" (upper bound)" if b.get("upper_bound") else "")
            lines.append(ol_row(label, b["open_loop"], "–"))
    for v, e in metrics["variants"].items():
        if "open_loop" in e:
            seeds = ",".join(map(str, e["seeds"]))
            lines.append(ol_row(v, e["open_loop"]["model"], seeds))
            lines.append(ol_row(f"{v}: its top-1 anchor", e["open_loop"]["top1_anchor"], seeds))
    lines += ["", "Model minus constant velocity, expert ADE per row (m; * = the interval "
              "excludes 0):", ""]
    for v, e in metrics["variants"].items():
        if "model_minus_cv_expert_ade" in e:
            lines.append(f"- {v}: {_t(e['model_minus_cv_expert_ade'])}")
    lines += ["", "## Closed loop (drive, held-out episodes)", ""]
    cl_rows = [(k.replace("_", " "), b["closed_loop"]) for k, b in metrics["baselines"].items()
               if "closed_loop" in b]
    cl_rows += [(v, e["closed_loop"]) for v, e in metrics["variants"].items()
                if e.get("closed_loop")]
    if cl_rows:
        abil = sorted({a for _, c in cl_rows for a in c["abilities"]})
        lines += ["| driver | episodes | DS | SR (%) | efficiency | comfort | "
                  + " | ".join(abil) + " |", "|---" * (6 + len(abil)) + "|"]
        for name, c in cl_rows:
            lines.append(f"| {name} | {c['episodes']} | {_f(c['ds'], 1)} | {_f(c['sr'], 1)} | "
                         f"{_f(c['efficiency'], 1)} | {_f(c['comfort'], 1)} | "
                         + " | ".join(_f(c["abilities"].get(a), 0) for a in abil) + " |")
        ends = sorted({e for _, c in cl_rows for e in c.get("ends", {})})
        if ends:
            lines += ["", "How the episodes ended (episodes per run, mean ± std over seeds):", "",
                      "| driver | " + " | ".join(e.replace("_", " ") for e in ends) + " |",
                      "|---" * (1 + len(ends)) + "|"]
            lines += [f"| {name} | " + " | ".join(_f(c.get("ends", {}).get(e), 1) for e in ends)
                      + " |" for name, c in cl_rows]
        vs_cv = [(v, e["model_minus_cv_closed_loop"]) for v, e in metrics["variants"].items()
                 if "model_minus_cv_closed_loop" in e]
        if vs_cv:
            lines += ["", "Model minus constant velocity, per episode (DS points, SR points; "
                      "* = the interval excludes 0):", ""]
            lines += [f"- {v}: DS {_t(t['ds'], 1)}, SR {_t(t['success'], 1)}" for v, t in vs_cv]
    if metrics["paired_tests"]:
        lines += ["", "## Adjacent variants, paired (a - b; * = the 95 % interval excludes 0)",
                  "", "| a | b | expert ADE (m) | dream ADE (m) | expert comfort (points) | DS "
                  "| SR (points) |", "|---|---|---|---|---|---|---|"]
        for t in metrics["paired_tests"]:
            lines.append(f"| {t['a']} | {t['b']} | {_t(t.get('expert_ade'))} | "
                         f"{_t(t.get('dream_ade'))} | {_t(t.get('expert_comfort'), 1)} | "
                         f"{_t(t.get('ds'), 1)} | {_t(t.get('success'), 1)} |")
    return "\n".join(lines) + "\n"


def _plot(metrics: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(metrics["variants"])
    fig, axes = plt.subplots(1, 2, figsize=(10, 0.5 * len(names) + 2.5))
    for ax, (title, get) in zip(axes, (
            ("expert ADE (m), open loop", lambda e: e.get("open_loop", {}).get("model", {})
             .get("expert", {}).get("ade")),
            ("driving score, closed loop", lambda e: (e.get("closed_loop") or {}).get("ds"))),
            strict=True):
        vals = [get(metrics["variants"][n]) or {"mean": np.nan, "std": 0.0} for n in names]
        ax.barh(range(len(names)), [v["mean"] for v in vals],
                xerr=[v.get("std", 0.0) for v in vals], color="#4c78a8")
        ax.set_yticks(range(len(names)), names, fontsize=8)
        ax.set_title(title, fontsize=9)
        ref = metrics["baselines"].get("constant_velocity", {})
        if "ADE" in title and "open_loop" in ref:
            ax.axvline(ref["open_loop"]["expert"]["ade"]["mean"], color="k", ls="--", lw=1,
                       label="constant velocity")
            ax.legend(fontsize=7)
        cvd = metrics["baselines"].get("constant_velocity", {})
        if "score" in title and "closed_loop" in cvd:
            ax.axvline(cvd["closed_loop"]["ds"]["mean"], color="k", ls="--", lw=1,
                       label="constant velocity")
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
