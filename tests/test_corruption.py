"""Every damaged input gets one line.

A real small output of every store kind is built once (from the real logs in ../shared/data, a
tiny 1+1-epoch run on top). Each case copies one store, damages one of its files in one way
(truncated, random bytes, a column dropped, a JSON list, an unknown format_version, no
format_version, another kind) and runs a command that reads that file. Each must exit 2 with
exactly one line on stderr naming the damaged file, no traceback, nothing at ``-o`` and the
inputs byte-identical afterwards.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from anchortools.cli.main import app

TINY = ["--hidden", "32", "--stage1-epochs", "1", "--stage2-epochs", "1", "--batch-size", "64"]
LOGS = ["robot_localization/test2.bag", "evo/nav2_turtlebot.mcap", "evo/tf_example.bag"]
LOG = "nav2_turtlebot"  # the log whose part files are damaged
SIM = "highway_seed0_0000"  # the simulated log (agents, camera frames)


def _ok(args: list[str]) -> None:
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, (args, res.output, res.exception)


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory, shared_data: Path) -> dict[str, Path]:
    """logs -> samples -> codebook -> targets, residuals, dataset -> run (1+1 epochs)."""
    import torch

    torch.set_num_threads(2)
    r = tmp_path_factory.mktemp("built")
    # one short simulated episode: agents and camera-frame tables in the log store
    _ok(["simulate", "-o", str(r / "sim"), "--scenario", "highway", "--episodes", "1",
         "--duration", "12", "--camera"])
    _ok(["ingest", *(str(shared_data / p) for p in LOGS), str(r / "sim"), "-o", str(r / "logs")])
    _ok(["normalize", str(r / "logs"), "-o", str(r / "samples")])
    _ok(["build-codebook", str(r / "samples"), "-o", str(r / "codebook"), "-k", "8",
         "--n-init", "1"])
    _ok(["soft-targets", str(r / "samples"), "--codebook", str(r / "codebook"), "-o",
         str(r / "targets")])
    _ok(["residual-stats", str(r / "samples"), "--codebook", str(r / "codebook"), "-o",
         str(r / "residuals")])
    _ok(["make-dataset", str(r / "samples"), "--codebook", str(r / "codebook"), "--logs",
         str(r / "logs"), "-o", str(r / "dataset")])
    _ok(["train", str(r / "dataset"), "--codebook", str(r / "codebook"), "--residuals",
         str(r / "residuals"), "-o", str(r / "run"), *TINY])
    return {k: r / k for k in
            ("logs", "samples", "codebook", "targets", "residuals", "dataset", "run")}


# --- damages ---------------------------------------------------------------------------------

def _truncate(f: Path) -> None:
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])


def _random(f: Path) -> None:
    n = f.stat().st_size
    f.write_bytes(np.random.default_rng(n).integers(0, 256, n, dtype=np.uint8).tobytes())


def _json_list(f: Path) -> None:
    f.write_text(json.dumps([json.loads(f.read_text())]))


def _edit_json(fn: Callable[[dict], None]) -> Callable[[Path], None]:
    def damage(f: Path) -> None:
        d = json.loads(f.read_text())
        fn(d)
        f.write_text(json.dumps(d))
    return damage


def _drop_column(col: str) -> Callable[[Path], None]:
    def damage(f: Path) -> None:
        t = pq.read_table(f)
        pq.write_table(t.drop_columns([col]), f)
    return damage


BYTES = {"truncate": _truncate, "random": _random}
JSON = {**BYTES, "list": _json_list}
META = {
    **JSON,
    "v99": _edit_json(lambda d: d.update(format_version=99)),
    "no_version": _edit_json(lambda d: d.pop("format_version")),
    "other_kind": _edit_json(lambda d: d.update(kind="eval")),
    "unknown_kind": _edit_json(lambda d: d.update(kind="bogus")),
}


def _parquet(*cols: str) -> dict[str, Callable[[Path], None]]:
    return {**BYTES, **{f"drop_{c}": _drop_column(c) for c in cols}}


# --- commands (each reads the damaged store; the others come intact from ``built``) ----------

def _cmd(name: str) -> Callable[[dict[str, Path], Path], list[str]]:
    def args(s: dict[str, Path], out: Path) -> list[str]:
        o = ["-o", str(out)]
        return {
            "normalize": ["normalize", str(s["logs"]), *o],
            "build-codebook": ["build-codebook", str(s["samples"]), *o, "-k", "8", "--n-init",
                               "1"],
            "build-codebook-minibatch": ["build-codebook", str(s["samples"]), *o, "-k", "8",
                                         "--method", "minibatch"],
            "build-codebook-init": ["build-codebook", str(s["samples"]), *o, "--init-from",
                                    str(s["codebook"])],
            "soft-targets": ["soft-targets", str(s["samples"]), "--codebook", str(s["codebook"]),
                             *o],
            "residual-stats": ["residual-stats", str(s["samples"]), "--codebook",
                               str(s["codebook"]), *o],
            "make-dataset": ["make-dataset", str(s["samples"]), "--codebook", str(s["codebook"]),
                             "--logs", str(s["logs"]), *o],
            "train": ["train", str(s["dataset"]), "--codebook", str(s["codebook"]),
                      "--residuals", str(s["residuals"]), *o, *TINY],
            "resume": ["train", str(s["dataset"]), "--codebook", str(s["codebook"]),
                       "--residuals", str(s["residuals"]), "-o", str(s["run"]), *TINY,
                       "--stage2-epochs", "2", "--resume"],
            "eval": ["eval", str(s["run"]), "--dataset", str(s["dataset"]), "--split", "val", *o],
            "inspect": ["inspect", str(s.get("_damaged", ""))],
        }[name]
    return args


SAMPLE_READERS = ["build-codebook", "build-codebook-minibatch", "soft-targets", "residual-stats",
                  "make-dataset"]
#: store -> file -> (damages, commands that read that file)
PLAN: dict[str, dict[str, tuple[dict[str, Callable[[Path], None]], list[str]]]] = {
    "logs": {
        "manifest.json": (META, ["normalize", "make-dataset", "inspect"]),
        f"poses/log_id={LOG}/part-0.parquet": (_parquet("t_ns", "x"),
                                                ["normalize", "make-dataset"]),
        f"agents/log_id={SIM}/part-0.parquet": (_parquet("x", "agent_id"), ["make-dataset"]),
        f"frames/log_id={SIM}/part-0.parquet": (_parquet("offset"), ["make-dataset"]),
    },
    "samples": {
        "manifest.json": (META, [*SAMPLE_READERS, "inspect"]),
        f"samples/log_id={LOG}/part-0.parquet": (_parquet("future"), SAMPLE_READERS),
        # the same part without the columns only make-dataset reads (a second entry)
        f"samples/log_id={LOG}/part-0.parquet#": (
            {f"drop_{c}": _drop_column(c) for c in ("speed", "command", "target_point")},
            ["make-dataset"]),
    },
    "codebook": {
        "manifest.json": (META, ["soft-targets", "make-dataset", "train", "build-codebook-init",
                                 "inspect"]),
        "codebook.json": (META, ["soft-targets", "residual-stats", "make-dataset", "train"]),
        "anchors.npy": (BYTES, ["soft-targets", "residual-stats", "make-dataset", "train",
                                "build-codebook-init"]),
    },
    "targets": {
        "manifest.json": (META, ["inspect"]),
    },
    "residuals": {
        "manifest.json": (META, ["train", "inspect"]),
        "residuals.json": (META, ["train"]),
    },
    "dataset": {
        "info.json": (META, ["train", "eval", "inspect"]),
        "manifest.json": (META, ["train", "eval", "inspect"]),
        "train/part-0.parquet": (_parquet("trajectory", "prompt"), ["train", "inspect"]),
        "val/part-0.parquet": (_parquet("trajectory", "speed"), ["train", "eval"]),
    },
    "run": {
        "manifest.json": (META, ["eval", "resume", "inspect"]),
        "codebook.json": (META, ["eval"]),
        "anchors.npy": (BYTES, ["eval"]),
        "tokenizer.json": (JSON, ["eval"]),
        "checkpoints/last/state.json": (META, ["eval", "resume"]),
        "checkpoints/last/model.safetensors": (BYTES, ["resume"]),
        # eval reads the selected epoch's weights (checkpoints/best)
        "checkpoints/best/state.json": (META, ["eval"]),
        "checkpoints/best/model.safetensors": (BYTES, ["eval"]),
        "checkpoints/last/optimizer.pt": (BYTES, ["resume"]),
    },
}

CASES = [
    pytest.param(store, rel, dmg, cmd, id=f"{store}/{rel.rstrip('#')}-{dmg}-{cmd}")
    for store, files in PLAN.items()
    for rel, (damages, cmds) in files.items()
    for dmg in damages
    for cmd in cmds
    if not (cmd == "inspect" and dmg == "other_kind")  # inspect shows a store of any kind
]


def _tree_hash(root: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(p for p in root.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


@pytest.mark.parametrize(("store", "rel", "damage", "command"), CASES)
def test_damaged_file_gets_one_line(
    built: dict[str, Path], tmp_path: Path, store: str, rel: str, damage: str, command: str
) -> None:
    stores = dict(built)
    copy = tmp_path / "in" / store
    shutil.copytree(built[store], copy)
    stores[store] = copy
    stores["_damaged"] = copy
    target = copy / rel.rstrip("#")
    versioned = damage in ("v99", "no_version", "other_kind", "unknown_kind")
    if versioned and "format_version" not in json.loads(target.read_text()):
        pytest.fail(f"{rel} carries no format_version")
    PLAN[store][rel][0][damage](target)
    before = {k: _tree_hash(v) for k, v in stores.items() if k != "_damaged"}
    out = tmp_path / "out" / "result"
    out.parent.mkdir()
    res = CliRunner().invoke(app, _cmd(command)(stores, out))
    err = res.stderr.strip().splitlines()
    assert res.exit_code == 2, (res.exit_code, res.output[-2000:], repr(res.exception))
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert "Traceback" not in res.output
    assert str(target) in err[0] or (
        # a file's folder named with what is wrong in the file
        str(target.parent) in err[0] and target.name in err[0]
    ), err[0]
    assert list(out.parent.iterdir()) == [], list(out.parent.iterdir())
    assert before == {k: _tree_hash(v) for k, v in stores.items() if k != "_damaged"}


# --- never silently wrong --------------------------------------------------------------------

def _one_error(res, *needles: str) -> str:
    err = res.stderr.strip().splitlines()
    assert res.exit_code == 2, (res.exit_code, res.output[-2000:], repr(res.exception))
    assert len(err) == 1 and err[0].startswith("error: "), err
    for n in needles:
        assert n in err[0], (n, err[0])
    return err[0]


def test_time_unit_that_overflows_int64_names_column_and_range(
    tmp_path: Path, shared_data: Path
) -> None:
    csv = shared_data / "evo" / "V102_groundtruth.csv"  # '#timestamp' is in nanoseconds
    cols = ("t_ns=#timestamp,x=p_RS_R_x [m],y=p_RS_R_y [m],qw=q_RS_w [],qx=q_RS_x [],"
            "qy=q_RS_y [],qz=q_RS_z []")
    out = tmp_path / "logs"
    res = CliRunner().invoke(app, ["ingest", str(csv), "--map", cols, "--time-unit", "ms",
                                   "-o", str(out)])
    line = _one_error(res, str(csv), "'#timestamp'", "overflows int64")
    first = int(csv.read_text().splitlines()[1].split(",")[0])
    assert f"{first:.6g}" in line  # the range, in the column's own numbers
    assert not out.exists()
    # the same column read as nanoseconds is fine
    ok = CliRunner().invoke(app, ["ingest", str(csv), "--map", cols, "-o", str(out)])
    assert ok.exit_code == 0, ok.output


def test_times_file_holding_1e300_is_refused(tmp_path: Path, shared_data: Path) -> None:
    src = shared_data / "evo"
    shutil.copy(src / "KITTI_00_gt.txt", tmp_path / "KITTI_00_gt.txt")
    t = np.loadtxt(src / "KITTI_00_gt_times.txt")
    t[7] = 1e300
    np.savetxt(tmp_path / "KITTI_00_gt_times.txt", t)
    res = CliRunner().invoke(app, ["ingest", str(tmp_path / "KITTI_00_gt.txt"), "-o",
                                   str(tmp_path / "logs")])
    _one_error(res, "KITTI_00_gt_times.txt", "1e+300", "overflows int64")
    assert not (tmp_path / "logs").exists()


def test_nan_speed_never_reaches_a_prompt(built: dict[str, Path], tmp_path: Path) -> None:
    samples = tmp_path / "samples"
    shutil.copytree(built["samples"], samples)
    part = samples / "samples" / f"log_id={LOG}" / "part-0.parquet"
    t = pq.read_table(part)
    speed = t.column("speed").to_numpy().copy()
    speed[[0, 3]] = np.nan
    pq.write_table(t.set_column(t.schema.get_field_index("speed"), "speed",
                                pa.array(speed, pa.float32())), part)
    res = CliRunner().invoke(app, ["make-dataset", str(samples), "--codebook",
                                   str(built["codebook"]), "-o", str(tmp_path / "ds")])
    _one_error(res, str(part), "'speed'", "2 NaN")
    assert not (tmp_path / "ds").exists()
    # and the intact store's prompts hold no 'nan'
    import polars as pl

    prompts = pl.read_parquet(built["dataset"] / "*" / "*.parquet")["prompt"].to_list()
    assert prompts and not any("nan" in p.lower().split() for p in prompts)


def test_agents_with_nan_positions_are_dropped_and_counted(
    built: dict[str, Path], tmp_path: Path
) -> None:
    import polars as pl

    logs = tmp_path / "logs"
    shutil.copytree(built["logs"], logs)
    part = logs / "agents" / f"log_id={SIM}" / "part-0.parquet"
    t = pq.read_table(part)
    x = t.column("x").to_numpy().copy()
    x[::3] = np.nan
    i = t.schema.get_field_index("x")
    pq.write_table(t.set_column(i, t.schema.field(i), pa.array(x, pa.float64())), part)
    out = tmp_path / "ds"
    res = CliRunner().invoke(app, ["make-dataset", str(built["samples"]), "--codebook",
                                   str(built["codebook"]), "--logs", str(logs), "-o", str(out)])
    assert res.exit_code == 0, res.output
    n_bad = len(x[::3])
    assert f"log {SIM}: dropped {n_bad} agent row(s) with NaN" in res.stderr
    rows = pl.read_parquet(out / "*" / "*.parquet")
    assert np.isfinite(np.asarray(rows["agents"].to_numpy(), np.float64)).all()
    assert np.asarray(rows.filter(pl.col("log_id") == SIM)["agents_mask"].to_numpy()).any()
    assert not any("nan" in p.lower().split() for p in rows["prompt"].to_list())


def test_nan_in_a_model_input_column_is_refused_by_train(
    built: dict[str, Path], tmp_path: Path
) -> None:
    ds = tmp_path / "dataset"
    shutil.copytree(built["dataset"], ds)
    part = ds / "train" / "part-0.parquet"
    t = pq.read_table(part)
    speed = t.column("speed").to_numpy().copy()
    speed[5] = np.nan
    i = t.schema.get_field_index("speed")
    pq.write_table(t.set_column(i, t.schema.field(i), pa.array(speed, t.schema.field(i).type)),
                   part)
    out = tmp_path / "run"
    res = CliRunner().invoke(app, ["train", str(ds), "--codebook", str(built["codebook"]), "-o",
                                   str(out), *TINY])
    _one_error(res, str(part), "'speed'", "1 row(s) with NaN")
    assert not out.exists()


def test_eval_refuses_a_dataset_in_another_frame(built: dict[str, Path], tmp_path: Path) -> None:
    carla = tmp_path / "carla"
    _ok(["make-dataset", str(built["samples"]), "--codebook", str(built["codebook"]), "--frame",
         "carla", "-o", str(carla)])
    res = CliRunner().invoke(app, ["eval", str(built["run"]), "--dataset", str(carla), "--split",
                                   "val", "-o", str(tmp_path / "rep")])
    _one_error(res, str(carla / "info.json"), "'carla'", "'rep103'")
    assert not (tmp_path / "rep").exists()


def test_run_anchors_are_checked_against_their_sha(built: dict[str, Path], tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(built["run"], run)
    a = np.load(run / "anchors.npy")
    np.save(run / "anchors.npy", a * 1.5)  # a valid array, but not the run's anchors
    res = CliRunner().invoke(app, ["eval", str(run), "--dataset", str(built["dataset"]),
                                   "--split", "val", "-o", str(tmp_path / "rep")])
    _one_error(res, str(run / "anchors.npy"), "sha256")


class _NotATensor:
    """An object pickled into optimizer.pt: weights_only loading must refuse it."""


def test_optimizer_state_loads_weights_only(built: dict[str, Path], tmp_path: Path) -> None:
    import torch

    run = tmp_path / "run"
    shutil.copytree(built["run"], run)
    opt = run / "checkpoints" / "last" / "optimizer.pt"
    state = torch.load(opt, weights_only=True)
    state["smuggled"] = _NotATensor()
    torch.save(state, opt)
    before = _tree_hash(run)
    res = CliRunner().invoke(app, [*_cmd("resume")({**built, "run": run}, tmp_path / "x")])
    _one_error(res, str(opt), "unreadable optimizer state")
    assert _tree_hash(run) == before


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["simulate", "--duration", "inf", "--episodes", "1"], "duration must be finite"),
        (["eval", "RUN", "--dataset", "DS", "--batch-size", "0"], "batch_size must be >= 1"),
        (["make-dataset", "SAMPLES", "--codebook", "CB", "--gamma", "nan"], "--gamma must be"),
        (["make-dataset", "SAMPLES", "--codebook", "CB", "--speed-limit", "inf"],
         "--speed-limit must be"),
        (["soft-targets", "SAMPLES", "--codebook", "CB", "--gamma", "inf"], "--gamma must be"),
    ],
)
def test_bad_numbers_get_one_line(
    built: dict[str, Path], tmp_path: Path, args: list[str], needle: str
) -> None:
    names = {"RUN": "run", "DS": "dataset", "SAMPLES": "samples", "CB": "codebook"}
    args = [str(built[names[a]]) if a in names else a for a in args]
    res = CliRunner().invoke(app, [*args, "-o", str(tmp_path / "out")])
    _one_error(res, needle)
    assert not (tmp_path / "out").exists()


# --- folder search ---------------------------------------------------------------------------

def test_ingest_ends_on_symlink_loops_and_summarises_hidden_files(
    tmp_path: Path, shared_data: Path
) -> None:
    import subprocess
    import sys

    logs = tmp_path / "my_logs"
    (logs / "sub").mkdir(parents=True)
    shutil.copy(shared_data / "evo" / "nav2_turtlebot.mcap", logs / "sub")
    (logs / "again").symlink_to(".")
    (logs / "and_again").symlink_to(".")
    (logs / "sub" / "up").symlink_to("..")
    for name in (".DS_Store", ".notes", ".x", ".y"):
        (logs / name).write_text("not a log")
    (logs / ".git").mkdir()
    out = tmp_path / "logs"
    # a subprocess with a timeout: a regression must fail, not hang the suite
    cli = subprocess.run(
        [sys.executable, "-c", "from anchortools.cli.main import main; main()", "ingest",
         str(logs), "-o", str(out)],
        capture_output=True, text=True, timeout=120, check=False,
    )
    assert cli.returncode == 0, cli.stderr
    man = json.loads((out / "manifest.json").read_text())
    assert man["counts"]["logs"] == 1  # the one log, found once
    reasons = {Path(i["path"]).name: i["reason"] for i in man["ignored"]}
    assert {n for n, r in reasons.items() if r == "hidden"} == {
        ".DS_Store", ".notes", ".x", ".y", ".git"}
    assert {n for n, r in reasons.items() if "already searched" in r} == {
        "again", "and_again", "up"}
    warn = [w for w in cli.stderr.splitlines() if "hidden" in w]
    assert len(warn) == 1 and "ignored 5 hidden" in warn[0], cli.stderr
