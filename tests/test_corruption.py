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
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from anchortools.cli.main import app

TINY = ["--hidden", "32", "--stage1-epochs", "1", "--stage2-epochs", "1", "--batch-size", "64"]
LOGS = ["robot_localization/test2.bag", "evo/nav2_turtlebot.mcap", "evo/tf_example.bag"]
LOG = "nav2_turtlebot"  # the log whose part files are damaged


def _ok(args: list[str]) -> None:
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, (args, res.output, res.exception)


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory, shared_data: Path) -> dict[str, Path]:
    """logs -> samples -> codebook -> targets, residuals, dataset -> run (1+1 epochs)."""
    import torch

    torch.set_num_threads(2)
    r = tmp_path_factory.mktemp("built")
    _ok(["ingest", *(str(shared_data / p) for p in LOGS), "-o", str(r / "logs")])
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
            "inspect": ["inspect", str(next(v for k, v in s.items() if k == "_damaged"))],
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
    },
    "samples": {
        "manifest.json": (META, [*SAMPLE_READERS, "inspect"]),
        f"samples/log_id={LOG}/part-0.parquet": (_parquet("future"), SAMPLE_READERS),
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
        "checkpoints/last/model.safetensors": (BYTES, ["eval", "resume"]),
        "checkpoints/last/optimizer.pt": (BYTES, ["resume"]),
    },
}

CASES = [
    pytest.param(store, rel, dmg, cmd, id=f"{store}/{rel}-{dmg}-{cmd}")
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
    target = copy / rel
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
