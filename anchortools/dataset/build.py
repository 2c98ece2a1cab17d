"""``make-dataset``: SimLingo-style driving, commentary, VQA and dream rows, split by log.

Reads a sample store (``normalize``'s output), a codebook (``build-codebook``) and, optionally,
a log store (``ingest``) for the scene (agents, camera frames). Writes ``info.json``,
``manifest.json`` and ``{train,val,test}/part-N.parquet`` (:func:`row_schema`).

This module builds the rows (one builder per kind, :data:`ROW_BUILDERS`); its neighbours hold
the other jobs: :mod:`.config` (:class:`DatasetConfig`, every option of a build),
:mod:`.row_schema` (the columns), :mod:`.inputs` (the sample and log parts read and checked)
and :mod:`.writer` (the split part files).
"""

from __future__ import annotations

import dataclasses
import json
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

from anchortools.anchors.codebook import load_codebook
from anchortools.anchors.io import check_spec_match, samples_spec
from anchortools.anchors.soft_targets import compute_soft_targets
from anchortools.dataset import prompts as P
from anchortools.dataset.augment import (
    ShiftConfig,
    draw_shifts,
    shift_agents,
    shift_origin,
    shift_window,
)
from anchortools.dataset.commentary import commentary_texts, driving_facts
from anchortools.dataset.config import DEFAULT_MIX, KINDS, DatasetConfig, parse_mix
from anchortools.dataset.dream import Limits
from anchortools.dataset.frame_shift import log_store_camera
from anchortools.dataset.frames import to_frame
from anchortools.dataset.images import (
    FrameCache,
    FrameShift,
    ImageOptions,
    ImageStats,
    attach_images,
    image_fields,
)
from anchortools.dataset.inputs import (
    AGENT_COLUMNS,
    FRAME_COLUMNS,
    SAMPLE_COLUMNS,
    finite_agents,
    finite_column,
    log_partitions,
    read_parts,
    read_residual_scales,
    sample_groups,
    vector_column,
    xy_column,
)
from anchortools.dataset.instructions import make_dreams
from anchortools.dataset.row_schema import MODEL_COLUMNS, NULLABLE_COLUMNS, row_schema
from anchortools.dataset.safety import REFUSALS
from anchortools.dataset.scene import AGENT_FEATURES, CATEGORIES, LogScene, empty_scene
from anchortools.dataset.seeding import sample_keys, uniform
from anchortools.dataset.split import SPLITS, sample_store_split
from anchortools.dataset.vqa import vqa_pairs
from anchortools.dataset.writer import SplitWriter, fixed_list_array
from anchortools.errors import InputError
from anchortools.progress import progress_bar
from anchortools.schema import FORMAT_VERSION, point_array, xy_array
from anchortools.store import (
    OutputDir,
    file_sha256,
    parquet_rows,
    read_manifest,
    write_manifest,
)

if TYPE_CHECKING:
    from anchortools.sim.camera import CameraSpec

__all__ = [
    "DEFAULT_MIX",
    "KINDS",
    "MODEL_COLUMNS",
    "NULLABLE_COLUMNS",
    "DatasetConfig",
    "make_dataset",
    "parse_mix",
    "row_schema",
]

#: Draw streams of :func:`~anchortools.dataset.seeding.uniform` (fixed: rows are reproducible).
_S_KIND, _S_NAV, _S_MODE, _S_COMM, _S_VQA, _S_DREAM = 1, 2, 3, 10, 20, 100
_S_SHIFT_PICK, _S_SHIFT_LAT, _S_SHIFT_YAW = 200, 201, 202
#: sample-id suffix of a recovery row (``--augment shift``)
SHIFT_SUFFIX = "~shift"


@dataclasses.dataclass(frozen=True)
class RowSettings:
    """What every row of one build shares: ``make_dataset``'s resolved options."""

    spec: dict[str, Any]
    anchors: np.ndarray
    mix: dict[str, float]
    seed: int
    max_agents: int
    top_n: int
    gamma: float
    limits: Limits
    schema: pa.Schema


@dataclasses.dataclass
class _KindInputs:
    """What the row builders of one log read (per sample, numpy)."""

    keys: np.ndarray
    speed: np.ndarray
    command: np.ndarray
    tp: np.ndarray
    use_cmd: np.ndarray
    future: np.ndarray
    path: np.ndarray
    accel: np.ndarray
    yaw_rate: np.ndarray
    scene: Any
    facts: Any
    head: list[str]
    steps: int
    dt: float
    speed_limit: float
    limits: Limits


@dataclasses.dataclass
class _KindRows:
    """What the row builders write (per row): the text, the trajectory to output, the dream."""

    prompt: np.ndarray
    answer_text: np.ndarray
    traj: np.ndarray
    dream_traj: np.ndarray
    dream_mode: np.ndarray
    itype: np.ndarray
    safe: np.ndarray
    reason: np.ndarray

    @classmethod
    def empty(cls, n: int, future: np.ndarray) -> _KindRows:
        def none() -> np.ndarray:
            return np.full(n, None, dtype=object)

        return cls(prompt=np.empty(n, dtype=object), answer_text=np.empty(n, dtype=object),
                   traj=future.copy(), dream_traj=np.full(future.shape, np.nan),
                   dream_mode=none(), itype=none(), safe=none(), reason=none())


def _driving_rows(c: _KindInputs, m: np.ndarray, out: _KindRows) -> None:
    """Plain driving rows: the driving prompt, the expert's trajectory."""
    for i in m:
        out.prompt[i] = P.driving_prompt(c.speed[i], c.command[i], c.tp[i], c.use_cmd[i])
        out.answer_text[i] = "Waypoints:"


def _commentary_rows(c: _KindInputs, m: np.ndarray, out: _KindRows) -> None:
    """Commentary rows: the answer explains the expert's next action before the waypoints."""
    texts = commentary_texts(_subset_facts(c.facts, m), _subset_scene(c.scene, m), c.keys[m],
                             _S_COMM)
    for i, txt in zip(m, texts, strict=True):
        out.prompt[i] = f"{c.head[i]} What should the ego do next?"
        out.answer_text[i] = f"{txt} Waypoints:"
        out.itype[i] = "commentary"


def _vqa_rows(c: _KindInputs, m: np.ndarray, out: _KindRows) -> None:
    """VQA rows: a question about the scene, its answer computed from the data."""
    pairs = vqa_pairs(c.speed[m], c.command[m], _subset_facts(c.facts, m),
                      _subset_scene(c.scene, m), c.keys[m], _S_VQA)
    for i, (qkey, q, a) in zip(m, pairs, strict=True):
        out.prompt[i] = f"{c.head[i]} Q: {q}"
        out.answer_text[i] = f"A: {a} Waypoints:"
        out.itype[i] = f"vqa_{qkey}"


def _dream_rows(c: _KindInputs, m: np.ndarray, out: _KindRows) -> None:
    """Dream rows: an instruction rolled out, followed (or refused in safety mode when unsafe)."""
    dreams = make_dreams(c.keys[m], c.future[m], c.path[m], c.speed[m], c.accel[m],
                         c.yaw_rate[m], _subset_scene(c.scene, m), c.steps, c.dt,
                         np.full(len(m), c.speed_limit), c.limits, _S_DREAM)
    mode_safety = uniform(c.keys[m], _S_MODE) < 0.5
    for j, i in enumerate(m):
        token = P.SAFETY_TOKEN if mode_safety[j] else P.INSTRUCTION_FOLLOWING_TOKEN
        out.prompt[i] = f"{token} {c.head[i]} {dreams.text[j]}"
        out.dream_mode[i] = "safety" if mode_safety[j] else "instruction_following"
        out.itype[i] = dreams.category[j]
        out.safe[i] = bool(dreams.safe[j])
        out.reason[i] = dreams.reason[j]
        out.dream_traj[i] = dreams.rollout.traj[j]
        if mode_safety[j] and not dreams.safe[j]:
            out.answer_text[i] = f"{REFUSALS[dreams.reason[j]]} Waypoints:"
        else:
            out.traj[i] = dreams.rollout.traj[j]
            out.answer_text[i] = "Following the given instruction. Waypoints:"


#: One row builder per kind, in :data:`KINDS` order.
ROW_BUILDERS = {"driving": _driving_rows, "commentary": _commentary_rows, "vqa": _vqa_rows,
                "dream": _dream_rows}


def _build_log(
    log: str,
    table: pa.Table,
    files: list[Path],
    scene_src: LogScene | None,
    speed_limit: float,
    rs: RowSettings,
    shift: tuple[np.ndarray, np.ndarray, float | None] | None = None,
) -> pa.Table:
    """The rows of one log's samples; with ``shift`` = ``(d, psi, recover_s)`` per sample,
    recovery rows instead (:mod:`anchortools.dataset.augment`), all of kind ``driving``."""
    spec, anchors, mix, seed = rs.spec, rs.anchors, rs.mix, rs.seed
    max_agents, top_n, gamma, limits, schema = (rs.max_agents, rs.top_n, rs.gamma, rs.limits,
                                                rs.schema)
    steps, dt = int(spec["steps"]), float(spec["dt"])
    hs, pp = int(spec.get("history_steps", 0)), int(spec.get("path_points", 20))
    n = table.num_rows
    where = files[0]
    future = xy_column(table, "future", steps, where)
    path = xy_column(table, "path", pp, where)
    history = xy_column(table, "history", hs, where)
    tp = vector_column(table, "target_point", 2, where)
    tpn = vector_column(table, "target_point_next", 2, where)
    speed = finite_column(table, "speed", where)
    accel = finite_column(table, "accel", where)
    yaw_rate = finite_column(table, "yaw_rate", where)
    command = table.column("command").to_numpy().astype(np.int64)
    t0 = table.column("t0_ns").to_numpy().astype(np.int64)
    delta = None
    if shift is not None:
        sh = shift_window(future, history, tp, tpn, path, shift[0], shift[1],
                          speed, dt, shift[2])
        future, path, tp, tpn = sh["future"], sh["path"], sh["target_point"], \
            sh["target_point_next"]
        history = sh["history"].astype(history.dtype)
        delta = sh["delta"]
    sids = table.column("sample_id").to_numpy(zero_copy_only=False).astype(str)
    keys = sample_keys(sids, seed)
    s_cnt = max(max_agents, 32)  # agents considered for safety (the row keeps max_agents)
    if scene_src is not None:
        scene = scene_src.gather(t0, steps, dt, s_cnt)
        frames = scene_src.frame_refs(t0)
    else:
        scene = empty_scene(n, s_cnt, steps)
        frames = [None] * n
    if shift is not None and delta is not None:
        scene = dataclasses.replace(scene, agents=shift_agents(scene.agents, scene.mask, delta,
                                                               shift[1]))
    # kinds
    probs = np.array([mix[k] for k in KINDS])
    kind_idx = np.minimum(
        np.searchsorted(np.cumsum(probs), uniform(keys, _S_KIND), side="right"), len(KINDS) - 1
    )
    kinds = np.array(KINDS, dtype=object)[kind_idx]
    if shift is not None:
        kinds[:] = "driving"
    use_cmd = uniform(keys, _S_NAV) < 0.5
    ctx = _KindInputs(
        keys=keys, speed=speed, command=command, tp=tp, use_cmd=use_cmd, future=future,
        path=path, accel=accel, yaw_rate=yaw_rate, scene=scene,
        facts=driving_facts(future, path, speed, command, dt, scene),
        head=[P.prompt_head(v, c, p, u)
              for v, c, p, u in zip(speed, command, tp, use_cmd, strict=True)],
        steps=steps, dt=dt, speed_limit=speed_limit, limits=limits,
    )
    out = _KindRows.empty(n, future)
    for kind, build in ROW_BUILDERS.items():
        idx = np.nonzero(kinds == kind)[0]
        if len(idx):
            build(ctx, idx, out)
    prompt, answer_text, traj, dream_traj = out.prompt, out.answer_text, out.traj, out.dream_traj
    dream_mode, itype, safe, reason = out.dream_mode, out.itype, out.safe, out.reason
    st = compute_soft_targets(traj.astype(np.float32), anchors, top_n=top_n, gamma=gamma)
    answers = [f"{a} {P.anchor_suffix(k)}" for a, k in zip(answer_text, st.anchor_id, strict=True)]
    agents = scene.agents[:, :max_agents]
    mask = scene.mask[:, :max_agents]
    is_dream = kinds == "dream"
    cols: dict[str, pa.Array] = {
        "sample_id": pa.array(sids, pa.string()),
        "log_id": pa.array([log] * n, pa.string()),
        "t0_ns": pa.array(t0, pa.int64()),
        "kind": pa.array(kinds.tolist(), pa.string()),
        "prompt": pa.array(prompt.tolist(), pa.string()),
        "answer": pa.array(answers, pa.string()),
        "trajectory": xy_array(traj),
        "anchor_id": pa.array(st.anchor_id, pa.int16()),
        "anchor_dist": pa.array(st.anchor_dist, pa.float32()),
        "topn_ids": fixed_list_array(st.topn_ids, pa.int16()),
        "topn_weights": fixed_list_array(st.topn_weights),
        "expert_future": xy_array(future),
        "dream_trajectory": xy_array(np.nan_to_num(dream_traj), mask=~is_dream),
        "target_point": point_array(tp),
        "target_point_next": point_array(tpn),
        "command": pa.array(command.astype(np.int8), pa.int8()),
        "nav_source": (table.column("nav_source").combine_chunks().cast(pa.string())
                       if "nav_source" in table.column_names
                       else pa.array(["driven"] * n, pa.string())),
        "speed": pa.array(speed.astype(np.float32), pa.float32()),
        "history": xy_array(history),
        "path": xy_array(path),
        "agents": fixed_list_array(agents.reshape(n, -1)),
        "agents_mask": fixed_list_array(mask, pa.bool_()),
        "frame_ref": pa.array(frames, type=schema.field("frame_ref").type),
        "dream_mode": pa.array(dream_mode.tolist(), pa.string()),
        "instruction_type": pa.array(itype.tolist(), pa.string()),
        "safe": pa.array(safe.tolist(), pa.bool_()),
        "unsafe_reason": pa.array(reason.tolist(), pa.string()),
    }
    return pa.Table.from_arrays([cols[f.name] for f in schema], schema=schema)


def _subset_scene(scene: Any, idx: np.ndarray) -> Any:
    return type(scene)(**{k: v[idx] for k, v in vars(scene).items()})


def _subset_facts(facts: Any, idx: np.ndarray) -> Any:
    return type(facts)(**{k: v[idx] for k, v in vars(facts).items()})


#: The codebook files a dataset carries (``DATASET/codebook/``), so that training needs no
#: other folder.
CODEBOOK_FILES = ("manifest.json", "codebook.json", "anchors.npy")


def _shifted_rows(
    log: str,
    table: pa.Table,
    files: list[Path],
    scene_src: LogScene | None,
    speed_limit: float,
    rs: RowSettings,
    cfg: ShiftConfig,
) -> tuple[pa.Table, np.ndarray, np.ndarray] | None:
    """One log's recovery rows, with each one's new ego origin ``delta`` ``(N, 2)`` in the old
    ego frame and its turn ``psi`` ``(N,)`` (None when no sample is picked)."""
    sids = table.column("sample_id").to_numpy(zero_copy_only=False).astype(str)
    keys = sample_keys(sids, rs.seed)
    speed = finite_column(table, "speed", files[0])
    picked, d, psi = draw_shifts(uniform(keys, _S_SHIFT_PICK), uniform(keys, _S_SHIFT_LAT),
                                 uniform(keys, _S_SHIFT_YAW), speed, cfg)
    idx = np.nonzero(picked)[0]
    if not len(idx):
        return None
    sub = table.take(pa.array(idx))
    col = sub.schema.get_field_index("sample_id")
    sub = sub.set_column(col, sub.schema.field(col),
                         pa.array([f"{s}{SHIFT_SUFFIX}" for s in sids[idx]], pa.string()))
    steps = int(rs.spec["steps"])
    future = xy_column(sub, "future", steps, files[0])
    rows = _build_log(log, sub, files, scene_src, speed_limit, rs,
                      shift=(d[idx], psi[idx], cfg.recover_s))
    return rows, shift_origin(future, d[idx]), psi[idx]


def _with_images(part: pa.Table, scene_src: LogScene | None, opts: ImageOptions,
                 stats: ImageStats, warnings: list[str], shift: FrameShift | None = None,
                 cache: FrameCache | None = None) -> pa.Table:
    """``part`` with its image columns (:func:`~anchortools.dataset.images.attach_images`)."""
    hist: list[list[dict[str, Any] | None]] | None = None
    if opts.history_frames:
        t0 = part.column("t0_ns").to_numpy()
        hist = (scene_src.frame_history_refs(t0, opts.history_frames) if scene_src is not None
                else [[None] * opts.history_frames for _ in range(part.num_rows)])
    return attach_images(part, hist, opts, stats, warnings, shift, cache)


def _augment_info(cfg: ShiftConfig | None, rows: int | None) -> dict[str, Any] | None:
    if cfg is None:
        return None
    out: dict[str, Any] = {"kind": "shift", **dataclasses.asdict(cfg)}
    if rows is not None:
        out["rows"] = int(rows)
    return out


def _embed_codebook(codebook_dir: Path, dest: Path) -> None:
    """Copy the codebook the rows were labelled with into the dataset."""
    import shutil

    dest.mkdir()
    for name in CODEBOOK_FILES:
        shutil.copy2(codebook_dir / name, dest / name)


def make_dataset(
    samples_dir: str | Path,
    codebook_dir: str | Path,
    out_dir: str | Path,
    config: DatasetConfig | None = None,
    *,
    logs_dir: str | Path | None = None,
    residuals_dir: str | Path | None = None,
    overwrite: bool = False,
    progress: bool = False,
    **options: Any,
) -> dict[str, Any]:
    """Build a dataset folder; return its ``info.json`` content.

    Args:
        samples_dir: sample store (kind ``samples``).
        codebook_dir: codebook folder (``anchors.npy``, ``codebook.json``).
        out_dir: output folder (written atomically).
        config: every option of the build (:class:`DatasetConfig`; default its defaults).
            ``info.json`` records it, resolved, under ``config``.
        logs_dir: optional log store for agents and camera frames.
        residuals_dir: optional ``residual-stats`` output (for the same codebook): its flow
            scales go into ``info.json`` (``residuals``), so that training needs no other
            folder.
        overwrite: replace an earlier dataset at ``out_dir``.
        progress: show progress on stderr (samples done; a bar on a terminal, else a line every
            few seconds: :mod:`anchortools.progress`).
        **options: :class:`DatasetConfig` fields that replace ``config``'s
            (``make_dataset(s, c, o, seed=3, mix="driving=1")``).

    With ``config.augment``, recovery rows (SimLingo's shift augmentation,
    :mod:`anchortools.dataset.augment`): in the train split only, a share of the moving samples
    get one extra ``driving`` row whose ego is shifted and turned, its label recovering onto
    the expert's path; their sample ids end in :data:`SHIFT_SUFFIX`. With ``config.images``,
    each row's camera frame (and its previous ones) goes into the row
    (:mod:`anchortools.dataset.images`); it needs ``logs_dir`` with a ``frames`` table.

    Raises:
        InputError: bad stores, mismatched trajectory specs, bad options.
        TypeError: an ``options`` key that is not a :class:`DatasetConfig` field.
    """
    samples_dir, codebook_dir = Path(samples_dir), Path(codebook_dir)
    inputs_in = [samples_dir, codebook_dir, logs_dir, residuals_dir]
    # refuse a bad -o before the work
    OutputDir(out_dir, overwrite=overwrite, inputs=inputs_in, kind="dataset")
    try:
        cfg = dataclasses.replace(config or DatasetConfig(), **options)
    except ValueError as err:
        raise InputError(out_dir, str(err)) from None
    weights, seed, max_agents, top_n = cfg.weights, cfg.seed, cfg.max_agents, cfg.top_n
    gamma, frame, augment, images = cfg.gamma, cfg.frame, cfg.augment, cfg.images
    if images is not None and logs_dir is None:
        raise InputError(out_dir, "--images needs --logs (the log store whose frames/ table "
                         "references the camera frames)")
    spec, s_manifest = samples_spec(samples_dir)
    codebook = load_codebook(codebook_dir)
    anchors, cb_meta = codebook.anchors, codebook.info
    cb_spec = cb_meta.get("spec") or {"steps": anchors.shape[1], "dt": spec["dt"]}
    check_spec_match(spec, samples_dir, cb_spec, codebook_dir)
    if anchors.shape[1] != int(spec["steps"]):
        raise InputError(
            codebook_dir / "anchors.npy",
            f"anchors have T={anchors.shape[1]}, samples have steps={spec['steps']}",
        )
    if not 1 <= top_n <= anchors.shape[0]:
        raise InputError(codebook_dir, f"top_n={top_n} is outside [1, K={anchors.shape[0]}]")
    residuals = (read_residual_scales(residuals_dir, codebook.sha256)
                 if residuals_dir is not None else None)
    steps = int(spec["steps"])
    hs, pp = int(spec.get("history_steps", 0)), int(spec.get("path_points", 20))
    groups = sample_groups(samples_dir)
    counts = {
        log: sum(parquet_rows(f) for f in fs) for log, fs in groups.items()
    }
    assignment, split_record, warnings = sample_store_split(samples_dir, s_manifest, groups)
    fr = split_record.get("fractions") or {}
    split = [float(fr.get(s, 0.0)) for s in SPLITS] if isinstance(fr, dict) else [0.0] * 3
    logs_path = Path(logs_dir) if logs_dir is not None else None
    camera: CameraSpec | None = None  # the top-down camera recovery rows' frames are shifted in
    parts: dict[str, dict[str, list[Path]]] = {}
    inputs: dict[str, Any] = {
        "samples": {
            "path": str(samples_dir.absolute()),
            "manifest_sha256": file_sha256(samples_dir / "manifest.json"),
            "samples_sha256": file_sha256(samples_dir / "samples"),
        },
        "codebook": {
            "path": str(codebook_dir.absolute()),
            "codebook_json_sha256": file_sha256(codebook_dir / "codebook.json"),
            "anchors_sha256": file_sha256(codebook_dir / "anchors.npy"),
        },
    }
    if residuals is not None:
        inputs["residuals"] = {k: residuals[k] for k in ("path", "residuals_json_sha256")}
    if logs_path is not None:
        read_manifest(logs_path, kind="log_store")
        parts = {t: log_partitions(logs_path, t) for t in ("poses", "agents", "frames")}
        if not parts["poses"]:
            raise InputError(logs_path, "log store has no poses/log_id=ID/ partitions")
        inputs["logs"] = {
            "path": str(logs_path.absolute()),
            "manifest_sha256": file_sha256(logs_path / "manifest.json"),
        }
        for t in ("poses", "agents", "frames"):
            if (logs_path / t).is_dir():
                inputs["logs"][f"{t}_sha256"] = file_sha256(logs_path / t)
        if images is not None and not parts["frames"]:
            raise InputError(logs_path, "--images: the log store has no frames/ table (no log "
                             "had a camera topic when it was ingested)")
        if images is not None and augment is not None:
            camera, how = log_store_camera(logs_path)
            if camera is None or camera.view != "ego":
                why = how if camera is None else "its frames are the world view"
                raise InputError(logs_path, "--images with --augment shift needs the top-down "
                                 "ego view of simulate --camera, to shift the frames with the "
                                 f"rows ({why})")
        missing = sorted(set(groups) - set(parts["poses"]))
        if missing:
            warnings.append(
                f"{len(missing)} log(s) not in the log store (no scene): "
                + ", ".join(missing[:5])
                + (" ..." if len(missing) > 5 else "")
            )
    schema = row_schema(steps, hs, pp, max_agents, top_n, frame)
    out_schema = schema if images is None else pa.schema([*schema, *image_fields(images)])
    img_stats = ImageStats()
    limits = Limits()
    settings = RowSettings(spec, anchors, weights, seed, max_agents, top_n, gamma, limits, schema)
    stats: dict[str, dict[str, Counter[str]]] = {
        s: {
            "kind": Counter(),
            "instruction_type": Counter(),
            "safe": Counter(),
            "dream_mode": Counter(),
            "nav_source": Counter(),
        }
        for s in SPLITS
    }
    n_scene = n_frames = n_shifted = 0
    with OutputDir(out_dir, overwrite=overwrite, inputs=inputs_in, kind="dataset") as tmp:
        writer = SplitWriter(tmp, out_schema, cfg.rows_per_part)
        bar = progress_bar(total=sum(counts.values()), unit="sample", desc="make-dataset",
                           enabled=progress)
        try:
            for log in sorted(groups):
                table = read_parts(groups[log], required=SAMPLE_COLUMNS)
                scene_src = None
                if logs_path is not None and log in parts["poses"]:
                    scene_src = LogScene(
                        log,
                        read_parts(parts["poses"][log], ["t_ns", "x", "y", "yaw"]),
                        finite_agents(read_parts(parts["agents"][log], required=AGENT_COLUMNS),
                                      log, warnings)
                        if parts["agents"].get(log) else None,
                        read_parts(parts["frames"][log], required=FRAME_COLUMNS)
                        if parts["frames"].get(log) else None,
                        logs_path,
                    )
                limit = cfg.speed_limit_for(log) / 3.6
                rows = _build_log(log, table, groups[log], scene_src, limit, settings)
                sp = assignment[log]
                parts_out: list[tuple[pa.Table, FrameShift | None]] = [(rows, None)]
                if augment is not None and sp == "train":
                    extra = _shifted_rows(log, table, groups[log], scene_src, limit,
                                          settings, augment)
                    if extra is not None:
                        n_shifted += extra[0].num_rows
                        fs = (FrameShift(extra[1], extra[2], camera.px_per_m, camera.ego_pixel)
                              if camera is not None else None)
                        parts_out.append((extra[0], fs))
                frames_seen: FrameCache = {}  # the log's decoded frames, for all its parts
                for part, fshift in parts_out:  # the log's rows, then its recovery rows
                    if images is not None:
                        part = _with_images(part, scene_src, images, img_stats, warnings,
                                            fshift, frames_seen)
                    writer.write(sp, to_frame(part, frame))
                    for col in ("kind", "instruction_type", "safe", "dream_mode", "nav_source"):
                        vals = part.column(col).to_pylist()
                        stats[sp][col].update(str(v).lower() for v in vals if v is not None)
                    if scene_src is not None:
                        n_scene += part.num_rows
                        n_frames += part.num_rows - part.column("frame_ref").null_count
                bar.update(rows.num_rows)
        finally:
            writer.close()
            bar.close()
        split_info = {
            s: {
                "rows": int(writer.rows[s]),
                "logs": sorted(g for g, a in assignment.items() if a == s),
                "files": int(writer.parts[s]),
                **{k: dict(sorted(v.items())) for k, v in stats[s].items()},
            }
            for s in SPLITS
        }
        info = {
            "format_version": FORMAT_VERSION,
            "kind": "dataset",
            "spec": spec,
            "codebook": {
                "path": str(codebook_dir.absolute()),
                "sha256": cb_meta.get("anchors_sha256") or inputs["codebook"]["anchors_sha256"],
                "codebook_json_sha256": inputs["codebook"]["codebook_json_sha256"],
                "K": int(anchors.shape[0]),
                "labels": cb_meta.get("labels"),
                "top_n": int(top_n),
                "gamma": float(gamma),
            },
            "tokens": {
                "anchor_control": P.ANCHOR_CONTROL_TOKEN,
                "anchor_format": P.ANCHOR_TOKEN_FORMAT,
                "target_point": P.TARGET_POINT_TOKEN,
                "safety": P.SAFETY_TOKEN,
                "instruction_following": P.INSTRUCTION_FOLLOWING_TOKEN,
            },
            "residuals": residuals,
            "mix": weights,
            "seed": int(seed),
            "split_fractions": dict(zip(SPLITS, (float(x) for x in split), strict=True)),
            "split_source": split_record["source"],
            "splits": split_info,
            "rows": int(sum(writer.rows.values())),
            "max_agents": int(max_agents),
            "frame": frame,
            "agent_features": list(AGENT_FEATURES),
            "agent_categories": list(CATEGORIES),
            "speed_limit_kmh": cfg.speed_limit_kmh,
            "rows_with_scene": int(n_scene),
            "rows_with_frame": int(n_frames),
            "augment": _augment_info(augment, n_shifted),
            "images": None if images is None else {**images.as_dict(), **img_stats.as_dict()},
            "columns": [f.name for f in out_schema],
            "config": cfg.to_dict(),
            "warnings": warnings,
        }
        (tmp / "info.json").write_text(json.dumps(info, indent=2) + "\n")
        _embed_codebook(codebook_dir, tmp / "codebook")
        write_manifest(
            tmp,
            "dataset",
            parameters={
                "mix": weights,
                "split": list(split),
                **{k: v for k, v in cfg.to_dict().items() if k != "mix"},
                "augment": _augment_info(augment, None),
            },
            inputs=inputs,
            counts={"rows": info["rows"], **{s: split_info[s]["rows"] for s in SPLITS}},
            warnings=warnings,
            samples_manifest_kind=s_manifest.get("kind"),
        )
    return info
