"""Camera frame decoding: ``read_frames`` against the libraries' own decoders, in one process.

Writes the same log (``/odom`` at 20 Hz, ``--frames`` JPEG ``sensor_msgs/CompressedImage``
frames of ``--size`` at 10 Hz, a gradient with grain so a frame is a camera-sized JPEG) as a
ROS 2 MCAP, a ROS 1 bag and a rosbag2 sqlite3 bag, ingests each with ``ingest()`` to get its
frame references, then times, per container:

- (a) all frames, (b) a sparse subset (``--sparse`` frames spread over the log);
- ours: ``read_frames(refs)``;
- the obvious alternative: MCAP, ``mcap_ros2`` ``iter_decoded_messages(topics=[camera])``;
  bags, ``rosbags`` ``AnyReader.messages`` + ``deserialize_cdr`` / ``deserialize_ros1``;
  each frame wanted decoded with Pillow (for (b) the alternative walks the topic and decodes
  only the wanted indices).

Pixels are checked equal between the two (max abs difference). Prints frames/s and the ratio,
the best of ``--repeat`` rounds in which the two take turns, and deletes its files.

    python benchmarks/frames.py --frames 300 --size 640x320 --sparse 10
"""

from __future__ import annotations

import argparse
import gc
import io
import json
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _pillow(data: Any) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(bytes(data))) as im:
        return np.asarray(im.convert("RGB"), dtype=np.uint8)


def alt_mcap(path: Path, topic: str, wanted: set[int]) -> dict[int, np.ndarray]:
    """mcap_ros2 decoded iteration of the camera topic; Pillow on the wanted frames."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for k, (_s, _c, _m, msg) in enumerate(reader.iter_decoded_messages(
                topics=[topic], log_time_order=False)):
            if k in wanted:
                out[k] = _pillow(msg.data)
    return out


def alt_bag(path: Path, topic: str, wanted: set[int]) -> dict[int, np.ndarray]:
    """rosbags AnyReader + deserialize of the camera topic; Pillow on the wanted frames."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    out = {}
    with AnyReader([path], default_typestore=get_typestore(Stores.LATEST)) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        for k, (conn, _t, raw) in enumerate(reader.messages(connections=conns)):
            if k in wanted:
                msg: Any = reader.deserialize(raw, conn.msgtype)
                out[k] = _pillow(msg.data)
    return out


def _race(fns: dict[str, Callable[[], Any]], repeat: int
          ) -> tuple[dict[str, Any], dict[str, float]]:
    """Best time of each function over ``repeat`` rounds, the functions taking turns (so a
    change in the machine's load hits both); a result is dropped before the next round."""
    best = dict.fromkeys(fns, float("inf"))
    last: dict[str, Any] = {}
    for _ in range(repeat):
        for name, fn in fns.items():
            last.pop(name, None)
            gc.collect()
            t0 = time.perf_counter()
            last[name] = fn()
            best[name] = min(best[name], time.perf_counter() - t0)
    return last, best


def _refs(log: Path, work: Path) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    from anchortools.ingest.pipeline import ingest

    out = work / f"store_{log.name}"
    ingest([log], out, progress=False)
    rows = pq.read_table(out / "frames").to_pylist()
    return sorted(rows, key=lambda r: r["offset"])


def bench_container(name: str, log: Path, alt: Callable[..., dict[int, np.ndarray]],
                    work: Path, sparse: int, repeat: int) -> list[dict[str, Any]]:
    """Both cases (all, sparse) for one container: rates, ratio, pixel difference."""
    from anchortools.ingest.frame_decode import read_frames
    from anchortools.testing.frame_logs import CAM_TOPIC

    refs = _refs(log, work)
    n = len(refs)
    pick = sorted(set(np.linspace(0, n - 1, sparse).round().astype(int).tolist()))
    rows = []
    for case, idx in (("all", list(range(n))), (f"sparse {len(pick)}/{n}", pick)):
        wanted = [refs[i] for i in idx]
        res, sec = _race({"ours": partial(read_frames, wanted),
                          "alt": partial(alt, log, CAM_TOPIC, set(idx))}, repeat)
        ours, theirs, t_ours, t_alt = res["ours"], res["alt"], sec["ours"], sec["alt"]
        assert ours.counts["decoded"] == len(idx) and len(theirs) == len(idx), (ours.counts,)
        diff = max(int(np.abs(a.astype(int) - theirs[i].astype(int)).max())
                   for a, i in zip(ours.frames, idx, strict=True))
        rows.append({"container": name, "case": case, "frames": len(idx),
                     "ours_fps": len(idx) / t_ours, "alt_fps": len(idx) / t_alt,
                     "ratio": t_alt / t_ours, "max_abs_diff": diff})
    return rows


def main(argv: list[str] | None = None) -> int:
    from anchortools.testing.frame_logs import write_camera_log

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--size", default="640x320", help="WIDTHxHEIGHT of the frames")
    ap.add_argument("--sparse", type=int, default=10, help="frames in the sparse case")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--noise", type=int, default=12, help="grain (levels) for camera-like JPEGs")
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args(argv)
    w, h = (int(v) for v in args.size.lower().split("x"))
    work = Path(tempfile.mkdtemp(prefix="frames_bench_", dir=args.workdir))
    try:
        logs = {
            "mcap": ("mcap", work / "cam.mcap"),
            "ros1 bag": ("ros1", work / "cam.bag"),
            "ros2 sqlite3": ("ros2", work / "cam_ros2"),
        }
        sizes = {}
        for name, (container, path) in logs.items():
            write_camera_log(path, container, n=args.frames, image="jpeg", size=(w, h),
                             quality=90, chunk_size=1 << 20, noise=args.noise)
            files = [path] if path.is_file() else list(path.rglob("*"))
            sizes[name] = sum(f.stat().st_size for f in files if f.is_file())
        results = []
        for name, (_c, path) in logs.items():
            alt = alt_mcap if name == "mcap" else alt_bag
            results += bench_container(name, path, alt, work, args.sparse, args.repeat)
        print(f"\n{args.frames} JPEG frames {w}x{h}; files: "
              + ", ".join(f"{k} {v / 1e6:.1f} MB" for k, v in sizes.items()))
        print(f"{'container':14s} {'case':16s} {'ours fr/s':>10s} {'alt fr/s':>10s} "
              f"{'ratio':>7s} {'max|d|':>6s}")
        for r in results:
            print(f"{r['container']:14s} {r['case']:16s} {r['ours_fps']:10.0f} "
                  f"{r['alt_fps']:10.0f} {r['ratio']:6.1f}x {r['max_abs_diff']:6d}")
        print(json.dumps(results))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
