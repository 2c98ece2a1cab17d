"""The command line as a whole: every command has --help with an example, and starting the CLI
imports no stage's heavy dependencies (each command imports its stage when it runs)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from typer.main import get_command
from typer.testing import CliRunner

from anchortools import __version__
from anchortools.cli.main import app

runner = CliRunner()
COMMANDS = sorted(get_command(app).commands)


def test_the_pipeline_commands_are_there() -> None:
    expected = {
        "ingest",
        "normalize",
        "build-codebook",
        "soft-targets",
        "residual-stats",
        "make-dataset",
        "inspect",
        "simulate",
    }
    assert expected <= set(COMMANDS)


@pytest.mark.parametrize("command", COMMANDS)
def test_help_has_an_example(command: str) -> None:
    res = runner.invoke(app, [command, "--help"])
    assert res.exit_code == 0, res.output
    assert "Example" in res.output and f"anchortools {command}" in res.output


@pytest.mark.parametrize("command", COMMANDS)
def test_help_as_installed_shows_no_type_on_flags(command: str) -> None:
    """The console script's command (``anchortools.cli.main.cli()``): an on/off flag takes no
    value, so its help row shows no ``<bool>``; the options that take one keep their type."""
    res = subprocess.run([sys.executable, "-m", "anchortools.cli.main", command, "--help"],
                         capture_output=True, text=True, env={**os.environ, "COLUMNS": "100"})
    assert res.returncode == 0, res.stderr
    assert "<bool>" not in res.stdout and "--help " in res.stdout
    assert "<path>" in res.stdout or "<text>" in res.stdout or "<int>" in res.stdout


def test_version() -> None:
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and res.output.strip() == f"anchortools {__version__}"


def test_starting_the_cli_imports_nothing_heavy() -> None:
    code = (
        "import sys, anchortools.cli.main; "
        "print(','.join(m for m in ('torch', 'numba', 'sklearn', 'scipy', 'matplotlib', "
        "'highway_env', 'polars', 'rosbags', 'mcap') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_an_error_under_json_is_a_json_document_too(tmp_path) -> None:
    """The console script with --json: bad input is still one line on stderr and exit 2, and
    stdout holds one JSON document with the message, so a caller parsing stdout sees it."""
    missing = tmp_path / "no_run"
    res = subprocess.run([sys.executable, "-m", "anchortools.cli.main", "eval", str(missing),
                          "--dataset", str(tmp_path), "-o", str(tmp_path / "rep"), "--json"],
                         capture_output=True, text=True)
    assert res.returncode == 2
    line = res.stderr.strip()
    assert len(line.splitlines()) == 1 and line.startswith(f"error: {tmp_path}")
    doc = json.loads(res.stdout)
    assert doc == {"error": {"message": line.removeprefix("error: "), "exit_code": 2}}
    plain = subprocess.run([sys.executable, "-m", "anchortools.cli.main", "eval", str(missing),
                            "--dataset", str(tmp_path), "-o", str(tmp_path / "rep")],
                           capture_output=True, text=True)
    assert plain.returncode == 2 and plain.stdout == ""  # without --json, stdout stays empty


def _bad_inputs(tmp: Path) -> dict[str, list[str]]:
    missing = str(tmp / "missing")
    return {
        "eval": ["eval", missing, "--dataset", str(tmp), "-o", str(tmp / "rep")],
        "ingest": ["ingest", str(tmp), "-o", str(tmp / "logs"), "--map", "no-pairs"],
        "normalize": ["normalize", missing, "-o", str(tmp / "samples")],
        "build-codebook": ["build-codebook", missing, "-o", str(tmp / "cb")],
        "train": ["train", missing, "-o", str(tmp / "run"), "--config", missing],
    }


@pytest.mark.parametrize("command", ["eval", "ingest", "normalize", "build-codebook", "train"])
def test_an_error_under_json_in_process_is_one_json_document(command: str, tmp_path: Path) -> None:
    """In-process callers (CliRunner, a program importing the app) get the same contract as the
    console script: under --json, bad input is exit 2, one line on stderr and one JSON document
    on stdout; without --json, stdout stays empty."""
    args = _bad_inputs(tmp_path)[command]
    res = runner.invoke(app, [*args, "--json"])
    assert res.exit_code == 2, res.output
    line = res.stderr.strip()
    assert len(line.splitlines()) == 1 and line.startswith("error: ")
    assert json.loads(res.stdout) == {"error": {"message": line.removeprefix("error: "),
                                                "exit_code": 2}}
    plain = runner.invoke(app, args)
    assert plain.exit_code == 2 and plain.stdout == ""


def test_every_json_document_starts_with_the_output_it_wrote(tmp_path: Path, capsys) -> None:
    from anchortools.cli.common import emit

    emit({"output": "relative/elsewhere", "n": 1}, True, "human", output=tmp_path / "x")
    doc = json.loads(capsys.readouterr().out)
    assert list(doc) == ["output", "n"] and doc["output"] == str((tmp_path / "x").absolute())
    emit({"n": 1}, True, "human", output=None)
    assert json.loads(capsys.readouterr().out) == {"output": None, "n": 1}
    emit({"n": 1}, False, "human", output=tmp_path)
    assert capsys.readouterr().out == "human\n"


def test_every_command_passes_its_output_to_emit() -> None:
    """Each command module hands emit() the folder it wrote (the one key every --json has)."""
    import ast

    for path in sorted(Path(__file__).parents[1].joinpath("anchortools", "cli").glob("*.py")):
        calls = [n for n in ast.walk(ast.parse(path.read_text()))
                 if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "emit"]
        assert all(any(k.arg == "output" for k in c.keywords) for c in calls), path.name
