"""Ingest speed: our MCAP / rosbag2 readers against the libraries' own decoders, in one process.

Writes a ROS 2 MCAP of at least ``--size-gb`` (nav_msgs/Odometry at 100 Hz plus a ~40 kB
sensor_msgs/CompressedImage at 10 Hz in the same zstd chunks of 1 MiB) and the same messages as
a rosbag2 sqlite3 bag, then times, on the same files:

- ours: ``read_mcap`` (and the whole ``ingest()`` pipeline when it exists);
- mcap_ros2 ``iter_decoded_messages(topics=[odom])`` (full decode to Python objects);
- the mcap library's raw ``iter_messages(topics=[odom])`` (no decode at all);
- on the bag: our ``read_ros2`` (when it exists) against rosbags + ``deserialize_cdr``.

It checks that our poses equal the library decoders' (max abs difference), measures the peak RSS
of our MCAP read in a child process, prints msgs/s and ratios, and deletes its files.

    python benchmarks/ingest.py --size-gb 1.0 --workdir /tmp
"""

from __future__ import annotations

import argparse
import gc
import importlib.util
import json
import math
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ODOM = "/odom"
IMAGE = "/camera/image_raw/compressed"
ODOM_HZ = 100
IMAGE_HZ = 10
IMAGE_BYTES = 40_000
T0_NS = 1_700_000_000_000_000_000


def _trajectory(n: int) -> dict[str, np.ndarray]:
    """A smooth drive at ~10 m/s with slowly varying curvature (float64)."""
    dt = 1.0 / ODOM_HZ
    t = np.arange(n) * dt
    speed = 10.0 + 3.0 * np.sin(t / 37.0)
    yaw_rate = 0.15 * np.sin(t / 11.0) + 0.05 * np.sin(t / 3.1)
    yaw = np.cumsum(yaw_rate) * dt
    x = np.cumsum(speed * np.cos(yaw)) * dt
    y = np.cumsum(speed * np.sin(yaw)) * dt
    z = 0.2 * np.sin(t / 50.0)
    return {"x": x, "y": y, "z": z, "yaw": yaw, "speed": speed, "yaw_rate": yaw_rate}


def write_logs(mcap_path: Path, bag_path: Path | None, size_gb: float) -> dict[str, int]:
    """Write the MCAP and (unless ``bag_path`` is None) the rosbag2 (sqlite3) bag with the same
    serialised messages."""
    import contextlib

    from mcap.writer import CompressionType, Writer
    from rosbags.rosbag2 import Writer as BagWriter
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    per_second = ODOM_HZ * 730 + IMAGE_HZ * (IMAGE_BYTES + 80)
    seconds = math.ceil(size_gb * 1e9 / per_second * 1.18)  # odometry compresses ~2x
    n_odom = seconds * ODOM_HZ
    traj = _trajectory(n_odom)
    rng = np.random.default_rng(0)
    # JPEG-like entropy: zstd cannot shrink the frames
    pool = [rng.integers(0, 256, IMAGE_BYTES, dtype=np.uint8) for _ in range(48)]

    odom_def, _ = ts.generate_msgdef("nav_msgs/msg/Odometry", ros_version=2)
    img_def, _ = ts.generate_msgdef("sensor_msgs/msg/CompressedImage", ros_version=2)
    cov = np.zeros(36)
    cov[[0, 7, 14, 21, 28, 35]] = [0.01, 0.01, 1e-3, 1e-3, 1e-3, 0.02]

    def odom_msg(i: int, stamp: int):
        Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
        G = "geometry_msgs/msg/"
        half = traj["yaw"][i] / 2
        pose = T[G + "Pose"](
            T[G + "Point"](traj["x"][i], traj["y"][i], traj["z"][i]),
            T[G + "Quaternion"](0.0, 0.0, math.sin(half), math.cos(half)),
        )
        twist = T[G + "Twist"](
            T[G + "Vector3"](traj["speed"][i], 0.0, 0.0),
            T[G + "Vector3"](0.0, 0.0, traj["yaw_rate"][i]),
        )
        return T["nav_msgs/msg/Odometry"](
            Header(Time(stamp // 10**9, stamp % 10**9), "odom"),
            "base_link",
            T[G + "PoseWithCovariance"](pose, cov),
            T[G + "TwistWithCovariance"](twist, cov),
        )

    def image_msg(i: int, stamp: int):
        Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
        return T["sensor_msgs/msg/CompressedImage"](
            Header(Time(stamp // 10**9, stamp % 10**9), "camera"), "jpeg", pool[i % len(pool)]
        )

    with open(mcap_path, "wb") as fh:
        w = Writer(fh, chunk_size=1024 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="ros2", library="anchortools-benchmark")
        s_odom = w.register_schema("nav_msgs/msg/Odometry", "ros2msg", odom_def.encode())
        s_img = w.register_schema("sensor_msgs/msg/CompressedImage", "ros2msg", img_def.encode())
        c_odom = w.register_channel(ODOM, "cdr", s_odom)
        c_img = w.register_channel(IMAGE, "cdr", s_img)
        with (BagWriter(bag_path, version=8) if bag_path is not None
              else contextlib.nullcontext()) as bag:
            if bag is not None:
                b_odom = bag.add_connection(ODOM, "nav_msgs/msg/Odometry", typestore=ts)
                b_img = bag.add_connection(IMAGE, "sensor_msgs/msg/CompressedImage",
                                           typestore=ts)
            step = ODOM_HZ // IMAGE_HZ
            for i in range(n_odom):
                log_t = T0_NS + i * (10**9 // ODOM_HZ) + 1_500_000  # 1.5 ms after the stamp
                stamp = log_t - 1_500_000
                data = bytes(ts.serialize_cdr(odom_msg(i, stamp), "nav_msgs/msg/Odometry"))
                w.add_message(c_odom, log_t, data, log_t, sequence=i)
                if bag is not None:
                    bag.write(b_odom, log_t, data)
                if i % step == 0:
                    j = i // step
                    img = bytes(
                        ts.serialize_cdr(image_msg(j, stamp), "sensor_msgs/msg/CompressedImage")
                    )
                    w.add_message(c_img, log_t + 3_000_000, img, log_t + 3_000_000, sequence=j)
                    if bag is not None:
                        bag.write(b_img, log_t + 3_000_000, img)
        w.finish()
    return {"odom": n_odom, "images": n_odom // (ODOM_HZ // IMAGE_HZ)}


# --------------------------------------------------------------------------------------------
# Timed readers


def _timed(fn):
    gc.collect()
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


def ours_mcap(path: Path):
    from anchortools.ingest.base import IngestOptions
    from anchortools.ingest.mcap_reader import read_mcap

    logs = list(read_mcap(path, IngestOptions()))
    return logs[0]


def lib_ros2_decoded(path: Path) -> dict[str, np.ndarray]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    t, x, y, yaw, sp = [], [], [], [], []
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _s, _c, _m, msg in reader.iter_decoded_messages(topics=[ODOM]):
            st = msg.header.stamp
            t.append(st.sec * 1_000_000_000 + st.nanosec)
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            x.append(p.x)
            y.append(p.y)
            yaw.append(math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z)))
            v = msg.twist.twist.linear
            sp.append(math.sqrt(v.x * v.x + v.y * v.y + v.z * v.z))
    return {"t_ns": np.array(t), "x": np.array(x), "y": np.array(y), "yaw": np.array(yaw),
            "speed": np.array(sp)}


def lib_raw(path: Path) -> int:
    from mcap.reader import make_reader

    n = 0
    with open(path, "rb") as fh:
        for _s, _c, m in make_reader(fh).iter_messages(topics=[ODOM]):
            n += len(m.data) > 0
    return n


def rosbags_decoded(bag: Path) -> dict[str, np.ndarray]:
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    t, x, y = [], [], []
    with Reader(bag) as r:
        conns = [c for c in r.connections if c.topic == ODOM]
        for conn, _ts, raw in r.messages(connections=conns):
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            st = msg.header.stamp
            t.append(st.sec * 1_000_000_000 + st.nanosec)
            x.append(msg.pose.pose.position.x)
            y.append(msg.pose.pose.position.y)
    return {"t_ns": np.array(t), "x": np.array(x), "y": np.array(y)}


def ours_bag(bag: Path):
    from anchortools.ingest.bag_reader import read_ros2
    from anchortools.ingest.base import IngestOptions

    return next(iter(read_ros2(bag, IngestOptions())))


def peak_rss_child(path: Path) -> tuple[float, float]:
    """Peak RSS (MB) of a child that imports everything, then of one that also reads ``path``."""
    code = (
        "import sys; sys.path.insert(0, {root!r});"
        "from anchortools.ingest.base import IngestOptions;"
        "from anchortools.ingest.mcap_reader import read_mcap;"
        "import numpy, mcap, mcap_ros2.decoder, zstandard;"
        "{body}"
        "print([int(ln.split()[1]) / 1024 for ln in open('/proc/self/status')"
        " if ln.startswith('VmHWM')][0])"
    )
    read = f"logs = list(read_mcap(__import__('pathlib').Path({str(path)!r}), IngestOptions()));"
    out = []
    for body in ("", read):
        res = subprocess.run(
            [sys.executable, "-c", code.format(root=str(ROOT), body=body)],
            capture_output=True, text=True, check=True,
        )
        out.append(float(res.stdout.strip().splitlines()[-1]))
    return out[0], out[1]


def _reused_counts(bag: Path) -> dict[str, int]:
    """Message counts of a bag written by :func:`write_logs` (from its metadata.yaml)."""
    import ruamel.yaml as ry

    info = ry.YAML(typ="safe").load((bag / "metadata.yaml").read_text())
    by_topic = {x["topic_metadata"]["name"]: int(x["message_count"])
                for x in info["rosbag2_bagfile_information"]["topics_with_message_count"]}
    return {"odom": by_topic[ODOM], "images": by_topic[IMAGE]}


def _maxdiff(a: np.ndarray, b: np.ndarray) -> float:
    if len(a) != len(b):
        return float("inf")
    if not len(a):
        return 0.0
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--size-gb", type=float, default=1.0, help="MCAP size to write (default 1.0)")
    ap.add_argument("--workdir", type=Path, default=None, help="where to write (default: tmp)")
    ap.add_argument("--keep", action="store_true", help="keep the written files")
    ap.add_argument("--reuse", type=Path, default=None, metavar="DIR",
                    help="time DIR/bench.mcap and DIR/bench_bag from an earlier --keep run "
                         "instead of writing new ones (DIR is left as it is)")
    args = ap.parse_args(argv)

    if args.reuse is not None:
        work = args.reuse
    else:
        work = Path(tempfile.mkdtemp(prefix="anchortools-bench-", dir=args.workdir))
    mcap_path, bag_path = work / "bench.mcap", work / "bench_bag"
    results: dict[str, object] = {}
    try:
        t = time.perf_counter()
        if args.reuse is not None:
            counts = _reused_counts(bag_path)
            verb = "reusing"
        else:
            counts = write_logs(mcap_path, bag_path, args.size_gb)
            verb = "wrote"
        size = mcap_path.stat().st_size
        n = counts["odom"]
        print(f"{verb} {size / 1e9:.2f} GB MCAP ({n} odometry, {counts['images']} images) and "
              f"the rosbag2 bag in {time.perf_counter() - t:.0f} s")
        results.update(mcap_bytes=size, odom_messages=n, image_messages=counts["images"])

        # import every reader first, so no timing below pays for imports
        import mcap.reader  # noqa: F401
        import mcap_ros2.decoder  # noqa: F401
        import rosbags.rosbag2  # noqa: F401

        import anchortools.ingest.mcap_reader  # noqa: F401

        rows: list[tuple[str, float, int]] = []
        log, t_ours = _timed(lambda: ours_mcap(mcap_path))
        rows.append(("ours read_mcap", t_ours, len(log.poses)))
        results["ours_info"] = {k: log.info.get(k) for k in ("pose_source", "clock", "reader_path")}
        if importlib.util.find_spec("anchortools.ingest.pipeline") is not None:
            from anchortools.ingest.pipeline import ingest

            out = work / "store"
            _, t_pipe = _timed(lambda: ingest([mcap_path], out, progress=False))
            rows.append(("ours ingest() pipeline (to Parquet)", t_pipe, n))
            shutil.rmtree(out, ignore_errors=True)
        ref, t_dec = _timed(lambda: lib_ros2_decoded(mcap_path))
        rows.append(("mcap_ros2 iter_decoded_messages", t_dec, len(ref["t_ns"])))
        n_raw, t_raw = _timed(lambda: lib_raw(mcap_path))
        rows.append(("mcap iter_messages (raw, no decode)", t_raw, n_raw))

        p = log.poses
        diffs = {
            "t_ns": _maxdiff(p.t_ns, ref["t_ns"]),
            "x": _maxdiff(p.x, ref["x"]),
            "y": _maxdiff(p.y, ref["y"]),
            "yaw": _maxdiff(p.yaw, ref["yaw"]),
            "speed": _maxdiff(p.speed, ref["speed"]),
        }
        results["mcap_max_abs_diff_vs_mcap_ros2"] = diffs
        del ref

        bag_ref, t_rb = _timed(lambda: rosbags_decoded(bag_path))
        rows.append(("rosbags + deserialize_cdr (bag)", t_rb, len(bag_ref["t_ns"])))
        if importlib.util.find_spec("anchortools.ingest.bag_reader") is not None:
            blog, t_bag = _timed(lambda: ours_bag(bag_path))
            rows.append(("ours read_ros2 (bag)", t_bag, len(blog.poses)))
            results["bag_max_abs_diff_vs_rosbags"] = {
                "t_ns": _maxdiff(blog.poses.t_ns, bag_ref["t_ns"]),
                "x": _maxdiff(blog.poses.x, bag_ref["x"]),
                "y": _maxdiff(blog.poses.y, bag_ref["y"]),
            }

        base, peak = peak_rss_child(mcap_path)
        results["rss_mb"] = {"imports_only": round(base, 1), "read_mcap": round(peak, 1)}

        print(f"\n{'reader':40s} {'s':>7s} {'msgs':>8s} {'msgs/s':>10s} {'file MB/s':>9s}")
        rates = {}
        for name, sec, count in rows:
            rates[name] = count / sec
            print(f"{name:40s} {sec:7.2f} {count:8d} {count / sec:10.0f} {size / 1e6 / sec:9.0f}")
        r_dec = rates["ours read_mcap"] / rates["mcap_ros2 iter_decoded_messages"]
        r_raw = rates["ours read_mcap"] / rates["mcap iter_messages (raw, no decode)"]
        print(f"\nours / mcap_ros2 decoded: {r_dec:.1f}x   (target >= 8x)")
        print(f"ours / mcap raw iteration: {r_raw:.1f}x")
        results["ratio_mcap_vs_ros2_decoded"] = r_dec
        results["ratio_mcap_vs_raw"] = r_raw
        if "ours read_ros2 (bag)" in rates:
            r_bag = rates["ours read_ros2 (bag)"] / rates["rosbags + deserialize_cdr (bag)"]
            print(f"ours read_ros2 / rosbags deserialize_cdr: {r_bag:.1f}x   (target >= 4x)")
            results["ratio_bag_vs_rosbags"] = r_bag
        print(f"peak RSS: imports only {base:.0f} MB, read_mcap {peak:.0f} MB "
              f"(file {size / 1e6:.0f} MB)")
        print("max abs diff vs mcap_ros2:", json.dumps(diffs))
        if "bag_max_abs_diff_vs_rosbags" in results:
            bag_diff = json.dumps(results["bag_max_abs_diff_vs_rosbags"])
            print("max abs diff bag vs rosbags:", bag_diff)
        results["rates_msgs_per_s"] = {k: round(v) for k, v in rates.items()}
        print(json.dumps(results, default=str))
    finally:
        if args.keep or args.reuse is not None:
            print(f"kept {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
