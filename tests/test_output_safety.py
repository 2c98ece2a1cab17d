"""Never lose data: --overwrite replaces only an anchortools output and never an input, one
writer per output, SIGTERM like SIGINT, dead runs' leftovers swept, no orphaned workers.

The store is real: KITTI 00's ground-truth poses (../shared/data/evo) ingested and normalized.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from anchortools.cli.common import guarded
from anchortools.cli.main import app
from anchortools.errors import InputError, Interrupted
from anchortools.store import (
    OutputDir,
    OutputLock,
    check_output,
    file_sha256,
    stale_siblings,
    write_manifest,
)

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-c", "from anchortools.cli.main import app; app()", *args]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}


def _tree(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` (hidden ones included) and its sha256."""
    return {str(p.relative_to(folder)): file_sha256(p) for p in sorted(folder.rglob("*"))
            if p.is_file()}


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory, shared_data: Path) -> Path:
    """STORE/{logs,samples} from KITTI 00, plus a user's notes file beside them."""
    root = tmp_path_factory.mktemp("safety") / "STORE"
    kitti = shared_data / "evo" / "KITTI_00_gt.txt"
    for args in (["ingest", str(kitti), "-o", str(root / "logs")],
                 ["normalize", str(root / "logs"), "-o", str(root / "samples")]):
        res = runner.invoke(app, args)
        assert res.exit_code == 0, res.output
    (root / "notes.txt").write_text("my notes\n")
    return root


def _one_error_line(res, exit_code: int = 2) -> str:
    assert res.exit_code == exit_code, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert "Traceback" not in res.output
    return lines[0]


def test_overwrite_never_deletes_an_input(store: Path, tmp_path: Path) -> None:
    before = _tree(store)
    samples = store / "samples"
    link = tmp_path / "link"
    link.symlink_to(store)
    cases = [
        (["-o", str(store), "--overwrite"], "contains the input"),  # the example
        (["-o", str(samples), "--overwrite"], "is the input"),
        (["-o", str(samples / "part"), "--overwrite"], "lies inside the input"),
        (["-o", str(link / "samples"), "--overwrite"], "is the input"),  # via a symlink
        (["-o", str(store / "notes.txt")], "is a file"),
        (["-o", str(store / "notes.txt"), "--overwrite"], "is a file"),
        (["-o", str(store / "notes.txt" / "cb")], "parent"),
    ]
    for extra, why in cases:
        res = runner.invoke(app, ["build-codebook", str(samples), "-k", "8", *extra])
        line = _one_error_line(res)
        assert why in line, (extra, line)
    # the input named through the symlink, the output by its real path
    res = runner.invoke(app, ["build-codebook", str(link / "samples"), "-k", "8",
                              "-o", str(store), "--overwrite"])
    assert "contains the input" in _one_error_line(res)
    assert _tree(store) == before
    assert sorted(p.name for p in store.parent.iterdir()) == ["STORE"]


def test_overwrite_replaces_only_an_anchortools_output(store: Path, tmp_path: Path) -> None:
    samples = str(store / "samples")
    user = tmp_path / "mine"
    user.mkdir()
    (user / "thesis.tex").write_text("years of work\n")
    res = runner.invoke(app, ["build-codebook", samples, "-k", "8", "-o", str(user),
                              "--overwrite"])
    assert "no readable manifest.json" in _one_error_line(res)
    (user / "manifest.json").write_text(json.dumps({"kind": "photos"}))
    res = runner.invoke(app, ["build-codebook", samples, "-k", "8", "-o", str(user),
                              "--overwrite"])
    assert "manifest kind 'photos'" in _one_error_line(res)
    (user / "manifest.json").write_text(json.dumps({"kind": "dataset"}))  # another stage's
    res = runner.invoke(app, ["build-codebook", samples, "-k", "8", "-o", str(user),
                              "--overwrite"])
    assert _one_error_line(res) == (
        f"error: {user}: --overwrite replaces only an earlier 'codebook' output, and this "
        "folder has manifest kind 'dataset'")
    assert (user / "thesis.tex").read_text() == "years of work\n"
    # an earlier output of the same kind is replaced; an empty folder is filled
    cb = tmp_path / "cb"
    res = runner.invoke(app, ["build-codebook", samples, "-k", "8", "-o", str(cb)])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["build-codebook", samples, "-k", "6", "-o", str(cb)])
    assert "exists and is not empty" in _one_error_line(res)
    res = runner.invoke(app, ["build-codebook", samples, "-k", "6", "-o", str(cb),
                              "--overwrite", "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads((cb / "codebook.json").read_text())["K"] == 6
    empty = tmp_path / "empty"
    empty.mkdir()
    res = runner.invoke(app, ["build-codebook", samples, "-k", "8", "-o", str(empty)])
    assert res.exit_code == 0 and (empty / "anchors.npy").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cb", "empty", "mine"]


def test_every_command_checks_its_inputs(store: Path, tmp_path: Path) -> None:
    """ingest, normalize and make-dataset refuse an -o over their inputs too (before work)."""
    logs, samples = store / "logs", store / "samples"
    cb = tmp_path / "cb"
    res = runner.invoke(app, ["build-codebook", str(samples), "-k", "8", "-o", str(cb)])
    assert res.exit_code == 0, res.output
    before = _tree(store)
    for args, why in [
        (["ingest", str(store / "notes.txt"), "-o", str(store), "--overwrite"], "contains"),
        (["normalize", str(logs), "-o", str(logs / "samples")], "lies inside"),
        (["normalize", str(logs), "-o", str(store), "--overwrite"], "contains"),
        (["make-dataset", str(samples), "--codebook", str(samples), "-o", str(samples),
          "--overwrite"], "is the input"),
        (["residual-stats", str(samples), "--codebook", str(cb), "-o", str(store),
          "--overwrite"], "contains"),
        (["soft-targets", str(samples), "--codebook", str(cb), "-o", str(cb / "t")],
         "lies inside"),
    ]:
        res = runner.invoke(app, args)
        assert why in _one_error_line(res), args
    assert _tree(store) == before


def test_check_output_library() -> None:
    with pytest.raises(InputError, match="is the input"):
        check_output("/a/b", inputs=["/a/b/"])
    assert check_output("/a/bc", inputs=["/a/b", None]) == Path("/a/bc")  # a prefix, no parent


def _lock_holder(out: Path) -> subprocess.Popen:
    """Another process that holds ``out``'s lock (for 120 s), returned once it does."""
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import time\nfrom anchortools.store import OutputLock\n"
         f"lock = OutputLock({str(out)!r}).acquire()\nprint('locked', flush=True)\n"
         "time.sleep(120)\n"],
        env=_env(), stdout=subprocess.PIPE, text=True,
    )
    assert holder.stdout is not None and holder.stdout.readline().strip() == "locked"
    return holder


def test_lock_refuses_a_second_writer(store: Path, tmp_path: Path) -> None:
    """A run holds the output's lock in another process: the CLI fails with one line naming
    it, writes nothing, and succeeds once the holder is gone."""
    out = tmp_path / "cb"
    holder = _lock_holder(out)
    try:
        res = subprocess.run(_cli("build-codebook", str(store / "samples"), "-k", "8", "-o",
                                  str(out)), env=_env(), capture_output=True, text=True,
                             timeout=120)
        assert res.returncode == 2, res.stderr
        assert res.stderr.strip().splitlines() == [
            f"error: {out}: another anchortools run (pid {holder.pid}) is writing this output; "
            "wait for it to finish or choose another -o"
        ]
        assert not out.exists()
        with pytest.raises(InputError, match="another anchortools run"):
            OutputLock(out).acquire()
    finally:
        holder.kill()
        holder.wait()
    res = runner.invoke(app, ["build-codebook", str(store / "samples"), "-k", "8", "-o",
                              str(out)])
    assert res.exit_code == 0, res.output
    # the lock file went with its holder's release (a killed holder leaves an unlocked file)
    assert sorted(p.name for p in tmp_path.iterdir()) in (["cb"], [".cb.lock", "cb"])


def test_a_held_lock_stops_a_stage_before_its_work(tmp_path: Path) -> None:
    """Constructing the stage's OutputDir (before any reading or fitting) already fails while
    another process holds the lock, naming its pid; this process's own lock is no holder, and
    once the holder is gone the same construction passes."""
    out = tmp_path / "out"
    holder = _lock_holder(out)
    try:
        with pytest.raises(InputError, match=f"another anchortools run \\(pid {holder.pid}\\)"):
            OutputDir(out)
        with pytest.raises(InputError):
            OutputLock(out).check_free()
        OutputDir(out, lock=OutputLock(tmp_path / "other").acquire())  # a held lock: no probe
    finally:
        holder.kill()
        holder.wait()
    OutputDir(out)  # the holder's flock went with it (its lock file may stay, unlocked)
    mine = OutputLock(out).acquire()
    try:
        OutputLock(out).check_free()  # this process's own lock
        with OutputDir(out, lock=mine) as tmp:
            (tmp / "x").write_text("x")
    finally:
        mine.release()
    assert (out / "x").read_text() == "x"


def test_failing_command_does_not_abort_under_background_work(tmp_path: Path) -> None:
    """A command that fails while its background work still runs exits with its own code and
    one line, whether that work ends within the wait (then the interpreter finalizes as usual)
    or not (then the process ends at once rather than finalize under a thread in C code)."""
    script = (
        "import sys, time\n"
        "import anchortools.cli.common as c\n"
        "from anchortools.background import start_thread\n"
        "from anchortools.errors import InputError\n"
        "c.SETTLE_S = float(sys.argv[2])\n"
        "def work():\n    time.sleep(float(sys.argv[1]))\n    print('work done', flush=True)\n"
        "def stage():\n    start_thread(work)\n    raise InputError('in.bag', 'truncated')\n"
        "try:\n    c.guarded(stage)\n"
        "except c.typer.Exit as e:\n    sys.exit(e.exit_code)\n"
    )
    for work_s, settle_s, finished in ((0.3, 10.0, True), (60.0, 0.3, False)):
        t0 = time.monotonic()
        res = subprocess.run([sys.executable, "-c", script, str(work_s), str(settle_s)],
                             env=_env(), capture_output=True, text=True, timeout=60)
        assert res.returncode == 2, res.stderr
        assert res.stderr.strip().splitlines() == ["error: in.bag: truncated"]
        assert ("work done" in res.stdout) is finished
        assert time.monotonic() - t0 < 30


def test_settle_waits_for_background_work() -> None:
    from anchortools.background import Background, settle

    job = Background(time.sleep, 0.5)
    assert not settle(0.01)
    assert settle(10.0)
    assert job.result() is None
    assert settle(0.0)


def test_two_concurrent_make_dataset_runs(store: Path, tmp_path: Path) -> None:
    """Two real processes on the same -o: exactly one writes, the other fails with one line
    (today both printed 'wrote' and the first's output was silently replaced)."""
    cb = tmp_path / "cb"
    res = runner.invoke(app, ["build-codebook", str(store / "samples"), "-k", "8", "-o",
                              str(cb)])
    assert res.exit_code == 0, res.output
    out = tmp_path / "ds"
    args = _cli("make-dataset", str(store / "samples"), "--codebook", str(cb), "-o", str(out),
                "--logs", str(store / "logs"))
    procs = [subprocess.Popen(args, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for _ in range(2)]
    results = [(p.wait(timeout=300), *p.communicate()) for p in procs]
    codes = sorted(r[0] for r in results)
    assert codes == [0, 2], results
    loser = next(r for r in results if r[0] == 2)
    lines = loser[2].strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {out}"), loser
    assert any(w in lines[0] for w in ("another anchortools run", "exists and is not empty",
                                       "another run wrote this output")), lines
    winner = next(r for r in results if r[0] == 0)
    assert winner[1].startswith(f"wrote {out}")
    assert json.loads((out / "manifest.json").read_text())["kind"] == "dataset"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cb", "ds"]


def test_stale_siblings_of_dead_runs_are_removed(tmp_path: Path) -> None:
    out = tmp_path / "store"
    dead, live = _dead_pid(), os.getpid()
    for name in (f".store.tmp-{dead}-0123abcd", f".store.tmp-{live}-0123abcd",
                 f".other.tmp-{dead}-0123abcd", ".store.tmp-0123abcd"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "part.parquet").write_bytes(b"half")
    assert [p.name for p in stale_siblings(out)] == [f".store.tmp-{dead}-0123abcd"]
    with OutputDir(out) as tmp:
        assert tmp.name.startswith(f".store.tmp-{os.getpid()}-")
        write_manifest(tmp, "samples")
    # only the dead owner's sibling of this output went; the live run's and others' stay
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [f".other.tmp-{dead}-0123abcd", f".store.tmp-{live}-0123abcd",
         ".store.tmp-0123abcd", "store"])


def test_killed_mid_replace_restores_the_previous_output(tmp_path: Path) -> None:
    """Killed between its two renames, a run leaves the old output in .NAME.old-PID-*: the
    next run puts it back before deciding anything."""
    out = tmp_path / "store"
    dead = _dead_pid()
    old = tmp_path / f".store.old-{dead}-89abcdef"
    old.mkdir()
    write_manifest(old, "samples", counts={"samples": 7})
    with pytest.raises(InputError, match="exists and is not empty"), OutputDir(out):
        pass
    assert json.loads((out / "manifest.json").read_text())["counts"] == {"samples": 7}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]
    with OutputDir(out, overwrite=True) as tmp:  # and --overwrite replaces it as usual
        write_manifest(tmp, "samples", counts={"samples": 8})
    assert json.loads((out / "manifest.json").read_text())["counts"] == {"samples": 8}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]


def test_output_written_by_another_run_meanwhile_is_not_replaced(tmp_path: Path) -> None:
    out = tmp_path / "store"
    late = OutputDir(out, overwrite=True)  # checked while out did not exist
    with OutputDir(out) as tmp:
        write_manifest(tmp, "samples", counts={"samples": 1})
    with pytest.raises(InputError, match="another run wrote this output"), late:
        pass
    assert json.loads((out / "manifest.json").read_text())["counts"] == {"samples": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]


_SLOW_WRITER = """
import sys, time
import typer
from anchortools.cli.common import guarded
from anchortools.store import OutputDir

def work():
    with OutputDir(sys.argv[1]) as tmp:
        (tmp / "half.parquet").write_bytes(b"x")
        print("writing", flush=True)
        time.sleep(120)

try:
    guarded(work)
except typer.Exit as e:
    sys.exit(e.exit_code)
"""


@pytest.mark.parametrize("sig, code, word", [(signal.SIGTERM, 143, "terminated"),
                                             (signal.SIGINT, 130, "interrupted")])
def test_sigterm_and_sigint_clean_up(tmp_path: Path, sig: int, code: int, word: str) -> None:
    out = tmp_path / "store"
    p = subprocess.Popen([sys.executable, "-c", _SLOW_WRITER, str(out)], env=_env(),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "writing"
    assert len(list(tmp_path.glob(".store.tmp-*"))) == 1
    p.send_signal(sig)
    _, err = p.communicate(timeout=60)
    assert p.returncode == code
    assert err.strip().splitlines() == [f"error: {word}; nothing was written"]
    assert list(tmp_path.iterdir()) == []  # no temporary sibling, no lock file


def test_sigkill_leftover_is_swept_by_the_next_run(tmp_path: Path) -> None:
    out = tmp_path / "store"
    p = subprocess.Popen([sys.executable, "-c", _SLOW_WRITER, str(out)], env=_env(),
                         stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "writing"
    p.kill()
    p.wait()
    left = sorted(p_.name for p_ in tmp_path.iterdir())
    assert left == [".store.lock", f".store.tmp-{p.pid}-" + left[1].rsplit("-", 1)[1]]
    with OutputDir(out) as tmp:
        write_manifest(tmp, "samples")
    assert sorted(p_.name for p_ in tmp_path.iterdir()) == ["store"]


def test_guarded_says_what_an_interrupt_left(tmp_path: Path, capsys) -> None:
    def stop() -> None:
        raise Interrupted(signal.SIGTERM, "RUN holds a checkpoint after epoch 1 of 4")

    with pytest.raises(typer.Exit) as exc:
        guarded(stop)
    assert exc.value.exit_code == 143
    assert capsys.readouterr().err == (
        "error: terminated; RUN holds a checkpoint after epoch 1 of 4\n")

    def write_then_stop() -> None:  # interrupted after its output was moved into place
        with OutputDir(tmp_path / "a") as tmp:
            write_manifest(tmp, "samples")
        raise KeyboardInterrupt

    with pytest.raises(typer.Exit) as exc:
        guarded(write_then_stop)
    assert exc.value.exit_code == 130
    assert capsys.readouterr().err == (
        f"error: interrupted; {tmp_path / 'a'} was written before the interrupt\n")


def test_commit_defers_signals_to_its_end() -> None:
    from anchortools.cli.common import terminate_as_interrupt
    from anchortools.store import _signals_deferred

    reached = False
    with pytest.raises(Interrupted), terminate_as_interrupt(), _signals_deferred():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
        reached = True  # the signal waited for the block's end
    assert reached


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
    return out


def _cmdline(pid: int) -> str:
    try:  # a short-lived child may be gone already
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
    except OSError:
        return ""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_killed_workers_run_leaves_no_orphans(shared_data: Path, tmp_path: Path,
                                              sig: int) -> None:
    out = tmp_path / "logs"
    inputs = [shared_data / "evo" / "KITTI_00_gt.txt", shared_data / "comma2k19",
              shared_data / "av2-api", shared_data / "robot_localization" / "test1.bag"]
    p = subprocess.Popen(_cli("ingest", *map(str, inputs), "-o", str(out), "--workers", "2"),
                         env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         text=True)
    deadline = time.monotonic() + 60
    workers: list[int] = []
    while time.monotonic() < deadline and p.poll() is None:
        workers = [c for c in _children(p.pid) if "spawn_main" in _cmdline(c)]
        if len(workers) >= 2:
            break
        time.sleep(0.05)
    assert p.poll() is None and len(workers) >= 2, "the run ended before its workers started"
    p.send_signal(sig)
    _, err = p.communicate(timeout=60)
    if sig == signal.SIGTERM:
        assert p.returncode == 143
        assert err.strip().splitlines() == ["error: terminated; nothing was written"]
    else:
        assert p.returncode == -signal.SIGKILL
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers), "worker processes outlived their parent"
    assert not out.exists()
    if sig == signal.SIGTERM:
        assert list(tmp_path.iterdir()) == []
