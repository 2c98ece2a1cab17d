"""Progress off a terminal: plain lines every few seconds, nothing for a short loop, a tqdm bar
on a terminal, and a real command's log carries them."""

from __future__ import annotations

import io
import os
import re
import subprocess
import sys
import time

import pytest
from tqdm.auto import tqdm

from anchortools.progress import EVERY_ENV, LineProgress, progress_bar


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_lines_every_interval_with_counts_rate_and_a_closing_line(monkeypatch) -> None:
    monkeypatch.setenv(EVERY_ENV, "0.01")
    out = io.StringIO()
    seen = []
    for i in progress_bar(range(6), desc="eval", unit="batch", stream=out):
        seen.append(i)
        time.sleep(0.015)
    assert seen == list(range(6))  # the wrapper yields every item once, in order
    lines = out.getvalue().splitlines()
    assert 2 <= len(lines) <= 7
    pat = re.compile(r"^eval: (\d+)/6 batch \((\d+\.\d) %\), [\d.,]+ batch/s, \d+ s")
    counts = [int(pat.match(ln).group(1)) for ln in lines]
    assert counts == sorted(counts) and counts[-1] == 6  # the last line is the final count
    assert "100.0 %" in lines[-1] and "eta" not in lines[-1]


def test_a_short_loop_prints_nothing_and_disabled_prints_nothing(monkeypatch) -> None:
    monkeypatch.delenv(EVERY_ENV, raising=False)  # the default 10 s
    out = io.StringIO()
    bar = progress_bar(total=100, desc="ingest", unit="log", stream=out)
    assert isinstance(bar, LineProgress)
    for _ in range(100):
        bar.update(1)
    bar.close()
    assert out.getvalue() == ""
    monkeypatch.setenv(EVERY_ENV, "0")  # 0: never
    bar = progress_bar(total=3, desc="x", stream=out)
    bar.update(3)
    bar.close()
    assert out.getvalue() == ""
    monkeypatch.setenv(EVERY_ENV, "0.0001")
    off = progress_bar(total=3, desc="x", stream=out, enabled=False)
    time.sleep(0.001)
    off.update(3)
    off.close()
    assert out.getvalue() == ""


def test_a_terminal_gets_the_tqdm_bar_and_postfix_reaches_the_line(monkeypatch) -> None:
    assert isinstance(progress_bar(total=2, stream=_Tty()), tqdm)
    monkeypatch.setenv(EVERY_ENV, "0.0001")
    out = io.StringIO()
    with progress_bar(total=None, desc="k-means", unit="iterations", stream=out) as bar:
        time.sleep(0.001)
        bar.set_postfix(loss="2.3100")
        bar.update(4)
    first = out.getvalue().splitlines()[0]
    assert first.startswith("k-means: 4 iterations, ") and first.endswith("loss=2.3100")
    assert "%" not in first  # no total, no share


def test_a_real_command_off_a_terminal_logs_progress(tmp_path, shared_data) -> None:
    """``anchortools ingest`` of a real log with its stderr in a pipe: the progress lines are in
    that log (the interval set to 0 s by the environment prints one per update)."""
    src = shared_data / "evo" / "ROS_example.bag"
    env = {**os.environ, EVERY_ENV: "0.000001"}
    cmd = [sys.executable, "-c", "from anchortools.cli.main import app; app()",
           "ingest", str(src), "-o", str(tmp_path / "store")]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    assert re.search(r"^ingest: 1/1 log \(100\.0 %\)", r.stderr, re.M), r.stderr


@pytest.mark.parametrize("bad", ["", "abc", "-3"])
def test_a_bad_interval_falls_back_to_a_sane_one(monkeypatch, bad) -> None:
    monkeypatch.setenv(EVERY_ENV, bad)
    bar = LineProgress(total=1, stream=io.StringIO())
    assert bar.every_s == 10.0
