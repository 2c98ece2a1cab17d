"""End to end: the ``anchortools`` commands as whole processes vs a user's own script.

What a user measures is the command, not the kernel: start-up imports, reading the store,
hashing the inputs for the manifest, the kernel (and numba's compile, unless cached), writing
Parquet, plots and the manifest. This benchmark times each command as a subprocess beside the
script a user would write to get the same result (also a subprocess: read the same input with
polars / the mcap library, call scikit-learn / numpy / mcap_ros2, write the result), alternately,
``--repeat`` times, and prints the medians (wall and CPU seconds) and the wall-time ratio
(user's script / command).

- ``build-codebook``: a sample store of ``--n`` samples (the project's format, futures from
  :func:`anchortools.testing.futures.ego_futures`, 20 logs); the command with its defaults
  (``-k 100``, train logs) against polars + ``KMeans(100, n_init=1)`` on the same train rows.
  Both inertias are recomputed in float64 on those rows.
- ``soft-targets``: the same store and the command's codebook; against polars + the plain-numpy
  per-waypoint top-8 (float32, argpartition, softmax), written as one Parquet file.
- ``ingest``: a ROS 2 MCAP of ``--size-gb`` (Odometry at 100 Hz + 40 kB images in the same
  zstd chunks, as ``benchmarks/ingest.py`` writes it); against ``mcap_ros2`` decoded iteration
  of the odometry, written as a poses Parquet file. The command runs with its default (one
  process) and with ``--workers N`` (``--ingest-workers``, default 2: the file's chunks split
  between N processes) in the same rotation; their stores are compared byte for byte.

Run: ``python benchmarks/cli_e2e.py [--n 1000000] [--size-gb 0.8] [--repeat 3]
[--only codebook,soft_targets,ingest] [--ingest-workers 2] [--baseline OTHER_CHECKOUT]
[--workdir DIR] [--keep]``
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

WORKS = ("codebook", "soft_targets", "ingest")
N_LOGS = 20

# ---------------------------------------------------------------------------------------------
# Inputs


def write_sample_store(folder: Path, n: int, steps: int = 10, dt: float = 0.25) -> None:
    """A sample store of ``n`` samples in ``N_LOGS`` logs (normalize's format and split)."""
    import pyarrow as pa

    from anchortools.normalize.split import assign_log_splits, split_counts
    from anchortools.schema import point_array, samples_schema, xy_array
    from anchortools.store import write_manifest, write_partition
    from anchortools.testing.futures import ego_futures

    history_steps, path_points = 4, 20
    schema = samples_schema(history_steps, steps, path_points)
    traj = ego_futures(n, steps=steps, dt=dt, seed=1)
    assert isinstance(traj, np.ndarray)
    fut = traj.reshape(n, -1)
    logs = [f"log{i:03d}" for i in range(N_LOGS)]
    splits, _ = assign_log_splits(logs)
    bounds = np.linspace(0, n, N_LOGS + 1).astype(int)

    for li, log in enumerate(logs):
        a, b = bounds[li], bounds[li + 1]
        m = b - a
        f = fut[a:b]
        speed = np.hypot(f[:, 0], f[:, 1]) / dt
        hist = -f[:, : 2 * history_steps][:, ::-1]
        table = pa.table(
            {
                "sample_id": pa.array([f"{log}_{i:07d}" for i in range(m)], pa.string()),
                "log_id": pa.array([log] * m, pa.string()),
                "segment": np.zeros(m, np.int32),
                "t0_ns": (np.arange(m, dtype=np.int64) * 100_000_000 + 10**18),
                "history": xy_array(hist.reshape(m, history_steps, 2)),
                "future": xy_array(f.reshape(m, steps, 2)),
                "path": xy_array(np.tile(np.arange(2 * path_points, dtype=np.float32),
                                         (m, 1)).reshape(m, path_points, 2)),
                "speed": speed.astype(np.float32),
                "accel": np.zeros(m, np.float32),
                "yaw_rate": np.zeros(m, np.float32),
                "target_point": point_array(np.tile([[20.0, 0.0]], (m, 1))),
                "target_point_next": point_array(np.tile([[45.0, 0.0]], (m, 1))),
                "command": np.full(m, 4, np.int8),
                "nav_source": pa.array(["driven"] * m, pa.string()),
                "split": pa.array([splits[log]] * m, pa.string()),
            },
            schema=schema,
        )
        write_partition(folder, "samples", log, table)
    spec = {"steps": steps, "dt": dt, "history_steps": history_steps,
            "path_points": path_points, "preset": "synthetic"}
    split = {"by": "log", "seed": 0, "fractions": {"train": 0.8, "val": 0.1, "test": 0.1},
             "logs": splits, "counts": split_counts(splits)}
    write_manifest(folder, "samples", spec=spec, counts={"samples": n}, split=split)


def write_mcap(path: Path, size_gb: float) -> dict[str, int]:
    """A ROS 2 MCAP as ``benchmarks/ingest.py`` writes it (Odometry @100 Hz + 40 kB images @10
    Hz, zstd chunks of 1 MiB), without the rosbag2 copy."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from ingest import write_logs

    return write_logs(path, None, size_gb)


# ---------------------------------------------------------------------------------------------
# The user's scripts (each run as ``python SCRIPT ARGS...``)

USER_CODEBOOK = '''
import sys
import numpy as np, polars as pl
from sklearn.cluster import KMeans
store, out, k = sys.argv[1], sys.argv[2], int(sys.argv[3])
df = pl.read_parquet(f"{store}/samples/**/*.parquet", columns=["future", "split"],
                     hive_partitioning=False)
df = df.filter(pl.col("split") == "train")
x = df["future"].to_numpy().astype(np.float32, copy=False).reshape(len(df), -1)
km = KMeans(n_clusters=k, n_init=1, random_state=0).fit(x)
np.save(out, km.cluster_centers_.astype(np.float32).reshape(k, -1, 2))
'''

USER_SOFT_TARGETS = '''
import sys
import numpy as np, polars as pl
store, anchors_npy, out = sys.argv[1:4]
top_n, gamma = int(sys.argv[4]), float(sys.argv[5])
df = pl.read_parquet(f"{store}/samples/**/*.parquet", columns=["sample_id", "future"],
                     hive_partitioning=False)
anchors = np.load(anchors_npy).astype(np.float32)
k, t = anchors.shape[:2]
traj = df["future"].to_numpy().astype(np.float32, copy=False).reshape(len(df), t, 2)
ax, ay = anchors[:, :, 0].T.copy(), anchors[:, :, 1].T.copy()
n = len(traj)
ids = np.empty((n, top_n), np.int16)
w = np.empty((n, top_n), np.float32)
dist = np.empty((n, top_n), np.float32)
for i0 in range(0, n, 8192):
    x = traj[i0:i0 + 8192]
    d = np.zeros((len(x), k), np.float32)
    for s in range(t):
        dx = x[:, s, 0, None] - ax[s]
        dy = x[:, s, 1, None] - ay[s]
        d += np.sqrt(dx * dx + dy * dy)
    d /= t
    part = np.argpartition(d, top_n - 1, axis=1)[:, :top_n]
    pd_ = np.take_along_axis(d, part, axis=1)
    o = np.argsort(pd_, axis=1)
    part, pd_ = np.take_along_axis(part, o, 1), np.take_along_axis(pd_, o, 1)
    e = np.exp(-(pd_ - pd_[:, :1]) / gamma)
    ids[i0:i0 + 8192], dist[i0:i0 + 8192] = part, pd_
    w[i0:i0 + 8192] = e / e.sum(axis=1, keepdims=True)
pl.DataFrame({"sample_id": df["sample_id"], "anchor_id": ids[:, 0], "anchor_dist": dist[:, 0],
              "topn_ids": ids, "topn_weights": w}).write_parquet(out)
'''

USER_INGEST = '''
import math, sys
import numpy as np, polars as pl
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
src, out = sys.argv[1], sys.argv[2]
t, x, y, z, yaw, sp = [], [], [], [], [], []
with open(src, "rb") as fh:
    reader = make_reader(fh, decoder_factories=[DecoderFactory()])
    for _s, _c, _m, msg in reader.iter_decoded_messages(topics=["/odom"]):
        st = msg.header.stamp
        t.append(st.sec * 1_000_000_000 + st.nanosec)
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        x.append(p.x); y.append(p.y); z.append(p.z)
        yaw.append(math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z)))
        v = msg.twist.twist.linear
        sp.append(math.sqrt(v.x * v.x + v.y * v.y + v.z * v.z))
pl.DataFrame({"t_ns": np.array(t, np.int64), "x": x, "y": y, "z": z, "yaw": yaw,
              "speed": np.array(sp, np.float32)}).write_parquet(out, compression="zstd")
'''


# ---------------------------------------------------------------------------------------------
# Running


def format_version_of(root: Path) -> int:
    """The on-disk format a checkout reads and writes (``anchortools.schema.FORMAT_VERSION``)."""
    res = subprocess.run(
        [sys.executable, "-c", "from anchortools.schema import FORMAT_VERSION; "
                               "print(FORMAT_VERSION)"],
        env=_env(root), cwd=root, capture_output=True, text=True, check=True)
    return int(res.stdout.strip())


def as_format1(src: Path, dst: Path) -> None:
    """A copy of sample store ``src`` in format 1, for a baseline checkout from before the
    nested (T, 2) columns: each nested geometry column stored flat as ``list<float32, 2T>``
    (the same values, row-major, the same field metadata) and ``format_version`` 1."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    shutil.copytree(src, dst)
    for f in sorted((dst / "samples").rglob("*.parquet")):
        table = pq.read_table(f)
        fields, cols = [], []
        for field, col in zip(table.schema, table.columns, strict=True):
            typ = field.type
            if pa.types.is_fixed_size_list(typ) and pa.types.is_fixed_size_list(typ.value_type):
                n = typ.list_size * typ.value_type.list_size
                values = col.combine_chunks().flatten().flatten()
                col = pa.FixedSizeListArray.from_arrays(values, n)
                field = pa.field(field.name, pa.list_(pa.float32(), n),
                                 nullable=field.nullable, metadata=field.metadata)
            fields.append(field)
            cols.append(col)
        pq.write_table(pa.Table.from_arrays(cols, schema=pa.schema(fields)), f,
                       compression="zstd")
    manifest = json.loads((dst / "manifest.json").read_text())
    manifest["format_version"] = 1
    (dst / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")


def _loadavg() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def _env(root: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(root) + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("ANCHORTOOLS_PROGRESS_EVERY", "0")
    return env


def _run(cmd: list[str], root: Path = ROOT) -> tuple[float, float]:
    """``(wall, CPU)`` seconds of ``cmd`` as a subprocess, with ``root``'s anchortools
    importable. CPU time (user + system, all threads) is what a busy machine inflates least."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    # run in the checkout: ``python -m`` puts the working directory first on sys.path
    res = subprocess.run(cmd, env=_env(root), cwd=root, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if res.returncode:
        raise SystemExit(f"failed ({res.returncode}): {' '.join(cmd)}\n{res.stderr[-3000:]}")
    return dt, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def _anchortools(*args: str) -> list[str]:
    return [sys.executable, "-m", "anchortools.cli.main", *args]


def _fit_rows(store: Path) -> np.ndarray:
    """The rows build-codebook fits by default (train logs), float32 (N, 2T)."""
    from anchortools.anchors.io import fit_selection, read_futures

    logs, _, _ = fit_selection(store, "train")
    fut = read_futures(store, logs=logs)
    return fut.traj.reshape(len(fut), -1)


def _inertia(x: np.ndarray, anchors: np.ndarray) -> float:
    from anchortools.anchors.kmeans import assign

    return float(assign(x, anchors.reshape(len(anchors), -1))[1].sum())


def _same_store(a: Path, b: Path) -> bool:
    """Whether two log stores hold the same Parquet files, byte for byte."""
    files_a = {p.relative_to(a): p for p in a.rglob("*.parquet")}
    files_b = {p.relative_to(b): p for p in b.rglob("*.parquet")}
    return bool(files_a) and files_a.keys() == files_b.keys() and all(
        files_a[k].read_bytes() == files_b[k].read_bytes() for k in files_a)


def _remove(p: Path) -> None:
    if p.is_dir():
        shutil.rmtree(p)
    else:
        p.unlink(missing_ok=True)


#: One contender: (label, argv given its output path, output path, anchortools checkout).
Contender = tuple[str, Callable[[Path], list[str]], Path, Path]


def _compare(name: str, contenders: list[Contender], repeat: int) -> dict[str, float]:
    """Run the contenders in turn ``repeat`` times, rotating which goes first (each removes its
    own output before it runs); print the median wall and CPU seconds and each one's wall-time
    ratio to the user's script (the last contender); return the medians by label (CPU ones
    under ``"LABEL cpu"``)."""
    times: dict[str, list[tuple[float, float]]] = {c[0]: [] for c in contenders}
    for r in range(repeat):
        shift = r % len(contenders)
        for label, argv, out, root in contenders[shift:] + contenders[:shift]:
            _remove(out)
            times[label].append(_run(argv(out), root))
    med = {label: statistics.median(w for w, _ in v) for label, v in times.items()}
    cpu = {f"{label} cpu": statistics.median(c for _, c in v) for label, v in times.items()}
    user = contenders[-1][0]
    for label, v in times.items():
        ratio = "" if label == user else (
            f"  user's / this {med[user] / med[label]:5.2f}x wall, "
            f"{cpu[user + ' cpu'] / cpu[label + ' cpu']:5.2f}x CPU")
        print(f"{name:14s} {label:18s} {med[label]:7.2f} s wall, {cpu[label + ' cpu']:7.2f} s "
              f"CPU{ratio}   (wall: {', '.join(f'{w:.2f}' for w, _ in v)})", flush=True)
    return {**med, **cpu}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000, help="samples in the sample store")
    ap.add_argument("--size-gb", type=float, default=0.8, help="size of the MCAP for ingest")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--k", type=int, default=100)
    ap.add_argument("--top-n", type=int, default=8)
    ap.add_argument("--only", default=",".join(WORKS),
                    help=f"comma-separated subset of {','.join(WORKS)} (or the command names "
                         "build-codebook, soft-targets)")
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--keep", action="store_true", help="keep the generated inputs")
    ap.add_argument("--ingest-workers", type=lambda t: [int(w) for w in t.split(",")],
                    default=[2], help="also time `ingest --workers N` for these N (comma-"
                                      "separated; 1 or empty for none)")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="another anchortools checkout whose commands run alongside (before "
                         "and after a change, in one run)")
    args = ap.parse_args(argv)
    aliases = {"build-codebook": "codebook", "soft-targets": "soft_targets"}
    only = [aliases.get(w.strip(), w.strip()) for w in args.only.split(",") if w.strip()]
    unknown = set(only) - set(WORKS)
    if unknown:
        ap.error(f"--only: unknown {sorted(unknown)}")

    work = Path(tempfile.mkdtemp(prefix="cli_e2e_", dir=args.workdir)).absolute()
    print(f"load average {_loadavg()}, "
          f"{os.cpu_count()} CPUs, workdir {work}", flush=True)
    scripts = {}
    for name, text in (("codebook", USER_CODEBOOK), ("soft_targets", USER_SOFT_TARGETS),
                       ("ingest", USER_INGEST)):
        scripts[name] = work / f"user_{name}.py"
        scripts[name].write_text(text)
    results: dict[str, dict[str, float]] = {}
    # the command from this checkout and (--baseline) from another, then the user's script
    roots = [("command", ROOT)] + ([("baseline command", args.baseline.absolute())]
                                   if args.baseline else [])

    def commands(name: str, argv: Callable[[Path, int], list[str]]) -> list[Contender]:
        """One contender per checkout; ``argv(out, i)``: checkout ``i``'s command line."""
        return [(label, lambda out, i=i: argv(out, i), work / f"{name}_{i}", root)
                for i, (label, root) in enumerate(roots)]

    def user(name: str, argv: Callable[[Path], list[str]], suffix: str) -> Contender:
        return ("user's script", argv, work / f"{name}_user{suffix}", ROOT)

    def record(name: str, med: dict[str, float], **extra: float) -> None:
        u = med["user's script"]
        results[name] = {**{f"{k} s": v for k, v in med.items()},
                         **{f"ratio ({k})": u / v for k, v in med.items()
                            if not k.endswith(" cpu") and k != "user's script"},
                         **{f"CPU ratio ({k[:-4]})": med["user's script cpu"] / v
                            for k, v in med.items()
                            if k.endswith(" cpu") and k != "user's script cpu"}, **extra}

    for label, root in roots:  # which code each label runs
        where = subprocess.run(
            [sys.executable, "-c", "import anchortools; print(anchortools.__file__)"],
            env=_env(root), cwd=root, capture_output=True, text=True)
        print(f"{label}: {where.stdout.strip()}", flush=True)
    try:
        store = work / "samples"
        stores: dict[int, Path] = {}  # checkout index -> its copy of the samples, if not store
        if {"codebook", "soft_targets"} & set(only):
            t0 = time.perf_counter()
            write_sample_store(store, args.n)
            print(f"sample store: {args.n:,} samples in {N_LOGS} logs "
                  f"({time.perf_counter() - t0:.1f} s to write)", flush=True)
            for i, (label, root) in enumerate(roots[1:], 1):  # a baseline of another format
                version = format_version_of(root)
                if version == 1 and format_version_of(ROOT) != 1:
                    as_format1(store, work / f"samples_{i}")
                    stores[i] = work / f"samples_{i}"
                    print(f"{label}: the same samples in its format 1", flush=True)
            # an untimed warm-up run from each checkout: numba's on-disk cache is then filled,
            # as it is for a user after their first run; each checkout's codebook for its
            # soft-targets
            for i, (_label, root) in enumerate(roots):
                _run(_anchortools("build-codebook", str(stores.get(i, store)), "-o",
                                  str(work / f"cb0_{i}"), "-k", str(args.k), "--overwrite"),
                     root)
        if "codebook" in only:
            cmd = commands("codebook", lambda out, i: _anchortools(
                "build-codebook", str(stores.get(i, store)), "-o", str(out), "-k", str(args.k)))
            usr = user("codebook", lambda out: [
                sys.executable, str(scripts["codebook"]), str(store), str(out), str(args.k)],
                ".npy")
            med = _compare("build-codebook", [*cmd, usr], args.repeat)
            x = _fit_rows(store)
            i_user = _inertia(x, np.load(usr[2]))
            extra = {}
            for label, _argv, out, _root in cmd:
                ratio = _inertia(x, np.load(out / "anchors.npy")) / i_user
                extra[f"inertia ratio ({label})"] = ratio
                print(f"{'':14s} inertia {label} / KMeans(n_init=1) {ratio:.5f}", flush=True)
            record("codebook", med, **extra)
        if "soft_targets" in only:
            cmd = commands("targets", lambda out, i: _anchortools(
                "soft-targets", str(stores.get(i, store)), "--codebook", str(work / f"cb0_{i}"),
                "-o", str(out), "--top-n", str(args.top_n)))
            usr = user("targets", lambda out: [
                sys.executable, str(scripts["soft_targets"]), str(store),
                str(work / "cb0_0" / "anchors.npy"), str(out), str(args.top_n), "0.5"],
                ".parquet")
            record("soft_targets", _compare("soft-targets", [*cmd, usr], args.repeat))
        if "ingest" in only:
            mc = work / "drive.mcap"
            t0 = time.perf_counter()
            counts = write_mcap(mc, args.size_gb)
            print(f"MCAP: {mc.stat().st_size / 1e9:.2f} GB, {counts['odom']:,} Odometry + "
                  f"{counts['images']:,} images ({time.perf_counter() - t0:.1f} s to write)",
                  flush=True)
            for _label, root in roots:  # warm-up (page cache, numba cache)
                _run(_anchortools("ingest", str(mc), "-o", str(work / "logs0"), "--overwrite"),
                     root)
            cmd = commands("logs", lambda out, _i: _anchortools("ingest", str(mc), "-o",
                                                                  str(out)))
            # the same command with --workers N: the file's chunks split between N processes
            par = [(f"command --workers {w}", lambda out, w=w: _anchortools(
                "ingest", str(mc), "-o", str(out), "--workers", str(w)),
                work / f"logs_w{w}", ROOT) for w in args.ingest_workers if w > 1]
            usr = user("logs", lambda out: [sys.executable, str(scripts["ingest"]), str(mc),
                                            str(out)], ".parquet")
            med = _compare("ingest", [*cmd, *par, usr], args.repeat)
            extra = {}
            for label, _argv, out, _root in par:
                same = _same_store(cmd[0][2], out)
                extra[f"speed-up ({label})"] = med["command"] / med[label]
                extra[f"CPU ratio ({label})"] = med[label + " cpu"] / med["command cpu"]
                print(f"{'':14s} {label}: {extra[f'speed-up ({label})']:.2f}x the wall time "
                      f"of one process, {extra[f'CPU ratio ({label})']:.2f}x its CPU; "
                      f"store identical: {same}", flush=True)
            record("ingest", med, **extra)
        print(f"load average {_loadavg()}")
        print(json.dumps(results, indent=1))
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
        else:
            print(f"kept {work}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
