"""ROS2 sqlite3 bag of nav_msgs/Odometry at 100 Hz: our reader vs rosbags + deserialize_cdr.

Run: ``python benchmarks/bench_bag_reader.py [n_messages]`` (default 200000). Writes the bag
to a temporary folder, reads it both ways in this process and prints messages/s and the ratio.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Writer
from rosbags.typesys import Stores, get_typestore

from anchortools.ingest.bag_reader import read_ros2
from anchortools.ingest.base import IngestOptions


def write_bag(path: Path, n: int) -> None:
    ts = get_typestore(Stores.ROS2_HUMBLE)
    g = ts.types
    cov = np.zeros(36)
    with Writer(path, version=8) as w:
        conn = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=ts)
        for i in range(n):
            t = 1_700_000_000 * 10**9 + i * 10_000_000
            msg = g["nav_msgs/msg/Odometry"](
                g["std_msgs/msg/Header"](g["builtin_interfaces/msg/Time"](t // 10**9, t % 10**9),
                                         "odom"),
                "base_link",
                g["geometry_msgs/msg/PoseWithCovariance"](g["geometry_msgs/msg/Pose"](
                    g["geometry_msgs/msg/Point"](i * 0.1, np.sin(i * 1e-3), 0.0),
                    g["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.0, 1.0)), cov),
                g["geometry_msgs/msg/TwistWithCovariance"](g["geometry_msgs/msg/Twist"](
                    g["geometry_msgs/msg/Vector3"](10.0, 0.0, 0.0),
                    g["geometry_msgs/msg/Vector3"](0.0, 0.0, 0.0)), cov),
            )
            w.write(conn, t, ts.serialize_cdr(msg, "nav_msgs/msg/Odometry"))


def baseline(path: Path) -> tuple[float, np.ndarray]:
    t0 = time.perf_counter()
    xs = []
    with AnyReader([path]) as r:
        for c, _, raw in r.messages():
            m = r.deserialize(raw, c.msgtype)
            xs.append(m.pose.pose.position.x)
    return time.perf_counter() - t0, np.asarray(xs)


def ours(path: Path) -> tuple[float, np.ndarray]:
    t0 = time.perf_counter()
    (raw,) = read_ros2(path, IngestOptions())
    return time.perf_counter() - t0, raw.poses.x


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 200_000
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / "odom_bag"
        write_bag(bag, n)
        tb, xb = baseline(bag)
        to, xo = ours(bag)
        assert np.array_equal(xb, xo), "readers disagree"
        print(f"{n} Odometry messages (rosbag2 sqlite3)")
        print(f"rosbags + deserialize_cdr : {n / tb:12,.0f} msg/s  ({tb:.2f} s)")
        print(f"anchortools read_ros2     : {n / to:12,.0f} msg/s  ({to:.2f} s)")
        print(f"ratio                     : {tb / to:.1f}x (target >= 4x)")


if __name__ == "__main__":
    main()
