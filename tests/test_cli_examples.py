"""Every example the CLI and the README give parses against the current options: each
``anchortools ...`` line in a command's --help and in the README's shell blocks is handed to
the command's parser (types, choices, required options), which is what copying it runs first."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
from typer.main import get_command
from typer.testing import CliRunner

from anchortools.cli.main import app

REPO = Path(__file__).resolve().parents[1]
ROOT = get_command(app)
COMMANDS = sorted(ROOT.commands)


def _commands_in(text: str) -> list[list[str]]:
    """The argument lists after ``anchortools`` (or a torchrun ``"$(which anchortools)"``) in
    ``text``'s lines, a trailing backslash joining a line to the next, a ``  #`` comment cut."""
    out, joined = [], re.sub(r"\\\n\s*", " ", text)
    for line in joined.splitlines():
        line = re.split(r"\s+#", line.strip(), maxsplit=1)[0]
        if "anchortools" not in line:
            continue
        try:
            tokens = shlex.split(line)
        except ValueError:
            continue
        starts = [i for i, t in enumerate(tokens) if t in ("anchortools", "$(which anchortools)")]
        if starts and tokens[starts[0] + 1:][:1] and tokens[starts[0] + 1] in COMMANDS:
            out.append(tokens[starts[0] + 1:])
    return out


def _parses(args: list[str]) -> None:
    name, rest = args[0], args[1:]
    ROOT.commands[name].make_context(name, rest)


@pytest.mark.parametrize("command", COMMANDS)
def test_every_help_example_parses(command: str) -> None:
    text = CliRunner().invoke(app, [command, "--help"], env={"COLUMNS": "80"}).stdout
    example = text.split("Example:", 1)[1].split("\nArguments:", 1)[0].split("\nOptions:", 1)[0]
    found = _commands_in(example)
    assert found, f"no example in {command} --help"
    for args in found:
        _parses(args)


def test_help_examples_are_never_wrapped() -> None:
    """At 80 columns too, each example prints on its own line(s) as written in the source."""
    for command in COMMANDS:
        text = CliRunner().invoke(app, [command, "--help"], env={"COLUMNS": "80"}).stdout
        doc = ROOT.commands[command].help or ""
        for line in doc.split("Example:", 1)[1].splitlines():
            if line.strip() and "\b" not in line:
                assert line.strip() in text, (command, line)


def _shell_blocks(markdown: str) -> list[str]:
    blocks, inside, shell, current = [], False, False, []
    for line in markdown.splitlines():
        if line.startswith("```"):
            if inside and shell:
                blocks.append("\n".join(current))
            inside, shell, current = not inside, line.strip() in ("```bash", "```sh"), []
        elif inside:
            current.append(line)
    return blocks


def _placeholder(token: str) -> bool:
    return bool(re.search(r"\.\.\.|^[A-Z][A-Z_]*$|^[A-Z][A-Z_]*[=,]|=[A-Z]+", token))


def _readme_commands() -> list[list[str]]:
    """Each concrete command line of the README's shell blocks, and beside it every option its
    comments offer (``# [--flag V]``; ``a|b`` tried one at a time) on the same command."""
    out = []
    for block in _shell_blocks((REPO / "README.md").read_text()):
        last: list[str] | None = None
        for line in block.splitlines():
            found = _commands_in(line)
            if found and not any(_placeholder(t) or "[" in t for t in found[0]):
                last = found[0]
                out.append(last)
            elif found:
                last = None
            if last is None or "#" not in line:
                continue
            for group in re.findall(r"\[(--[^\]]+)\]", line.split("#", 1)[1]):
                words = group.split()
                if any(_placeholder(w) for w in words):
                    continue
                if len(words) == 2 and "|" in words[1]:
                    out += [[*last, words[0], v] for v in words[1].split("|")]
                else:
                    out.append([*last, *words])
    return out


@pytest.mark.parametrize("args", _readme_commands(), ids=lambda a: " ".join(a)[:60])
def test_every_readme_command_parses(args: list[str]) -> None:
    _parses(args)


def _synopsis_options() -> list[tuple[str, str, str]]:
    """(file, command, --option) for every option a shell block of the README or docs/ names
    on an ``anchortools CMD`` line or the indented lines continuing it."""
    out = []
    for md in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]:
        for block in _shell_blocks(md.read_text()):
            command = None
            for line in block.splitlines():
                m = re.match(r"\s*anchortools\s+([a-z-]+)", line)
                if m and m.group(1) in COMMANDS:
                    command = m.group(1)
                elif not line.startswith((" ", "\t")):
                    command = None
                if command is not None:
                    out += [(md.name, command, o)
                            for o in re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", line)]
    return sorted(set(out))


@pytest.mark.parametrize(("doc", "command", "option"), _synopsis_options())
def test_every_option_the_docs_name_exists(doc: str, command: str, option: str) -> None:
    names = {o for p in ROOT.commands[command].params
             for o in (*p.opts, *getattr(p, "secondary_opts", ()))}
    assert option in names, f"{doc}: anchortools {command} has no {option}"


#: where a --help example may read from outside the examples: the real logs and your own
EXTERNAL = ("../shared/data", "my_logs")
#: Path parameters that name what a command writes
WRITTEN = ("output", "plot")


def _help_examples() -> list[list[str]]:
    out = []
    for command in COMMANDS:
        doc = ROOT.commands[command].help or ""
        out += _commands_in(doc.split("Example:", 1)[1])
    return out


def _paths(args: list[str]) -> tuple[set[str], set[str]]:
    """(folders read, folders written) by one example, from its parsed Path parameters."""
    name, rest = args[0], args[1:]
    params = ROOT.commands[name].make_context(name, rest).params
    read, written = set(), set()
    for key, value in params.items():
        for v in value if isinstance(value, (list, tuple)) else [value]:
            if isinstance(v, Path):
                (written if key in WRITTEN else read).add(v.as_posix().rstrip("/"))
    return read, written


def test_help_examples_chain() -> None:
    """Copied in order (simulate, ingest, normalize, ... compare), the --help examples run:
    every folder an example reads is one another example writes (or the real logs, or your own;
    a file inside a written folder counts as written, as train's --config RUN/config.json)."""
    examples = _help_examples()
    parsed = [_paths(a) for a in examples]
    written = set().union(*(w for _, w in parsed))
    assert {"out/logs", "out/samples", "out/codebook", "out/dataset", "out/run"} <= written
    for args, (read, _) in zip(examples, parsed, strict=True):
        for r in read:
            ok = any(r == w or r.startswith(w + "/") for w in (*EXTERNAL, *written))
            assert ok, f"anchortools {' '.join(args)}: reads {r}, which no --help example writes"
