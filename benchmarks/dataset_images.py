"""make-dataset with and without --images on the same stores: rows/s, what the frames cost, and
the dataset's size per 1,000 rows.

    python benchmarks/dataset_images.py SAMPLES CODEBOOK LOGS [--size 224x224] [--repeat 2]

The two builds alternate (``--repeat`` rounds, median wall time); the image build decodes every
referenced frame from its log once, resizes and encodes it (``anchortools.images.materialise``).
Beside them, the obvious script a user would write for the frames: for each row, open the MCAP
with ``mcap_ros2``, iterate the camera topic to the row's frame, decode it with Pillow, resize and
encode it (run on ``--script-rows`` rows and scaled to rows/s).
"""

from __future__ import annotations

import argparse
import io
import statistics
import tempfile
import time
from pathlib import Path

import pyarrow.parquet as pq


def _folder_bytes(d: Path) -> int:
    return sum(f.stat().st_size for f in d.rglob("*.parquet"))


def _script_rows_per_s(ds: Path, size: tuple[int, int], rows: int) -> float:
    """The user's loop: per row, find its frame by iterating the log's camera topic."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from PIL import Image

    refs = []
    for f in sorted(ds.glob("*/*.parquet")):
        refs += [r for r in pq.read_table(f, columns=["frame_ref"]).column(0).to_pylist() if r]
        if len(refs) >= rows:
            break
    refs = refs[:rows]
    t0 = time.perf_counter()
    for ref in refs:
        with open(ref["source"], "rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            for k, (_s, _c, _m, msg) in enumerate(
                    reader.iter_decoded_messages(topics=[ref["sensor"]])):
                if k == ref["offset"]:
                    im = Image.open(io.BytesIO(bytes(msg.data))).convert("RGB").resize(size)
                    buf = io.BytesIO()
                    im.save(buf, format="JPEG", quality=90)
                    break
    return len(refs) / (time.perf_counter() - t0)


def main() -> None:
    from anchortools.dataset.build import make_dataset
    from anchortools.dataset.images import ImageOptions
    from anchortools.images import ImageSpec, parse_size

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("samples", type=Path)
    ap.add_argument("codebook", type=Path)
    ap.add_argument("logs", type=Path)
    ap.add_argument("--size", default="224x224")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--script-rows", type=int, default=200)
    args = ap.parse_args()
    size = parse_size(args.size)
    # blank: rows without a frame stay, so both builds hold the same rows
    opts = ImageOptions(spec=ImageSpec(size=size), on_missing="blank")
    times: dict[str, list[float]] = {"plain": [], "images": []}
    with tempfile.TemporaryDirectory() as tmp:
        rows = 0
        sizes: dict[str, int] = {}
        for r in range(args.repeat):
            for name, img in (("plain", None), ("images", opts)):
                out = Path(tmp) / f"{name}{r}"
                t0 = time.perf_counter()
                info = make_dataset(args.samples, args.codebook, out, logs_dir=args.logs,
                                    images=img)
                times[name].append(time.perf_counter() - t0)
                rows = int(info["rows"])
                sizes[name] = _folder_bytes(out)
        script = _script_rows_per_s(Path(tmp) / "images0", size, args.script_rows)
    plain, images = (statistics.median(times[k]) for k in ("plain", "images"))
    print(f"{rows} rows, frames {size[0]}x{size[1]} JPEG q90, median of {args.repeat}")
    print("| build | wall s | rows/s | MB per 1,000 rows |")
    print("|---|---|---|---|")
    print(f"| make-dataset | {plain:.1f} | {rows / plain:.0f} | "
          f"{sizes['plain'] / rows / 1e3:.2f} |")
    print(f"| make-dataset --images | {images:.1f} | {rows / images:.0f} | "
          f"{sizes['images'] / rows / 1e3:.2f} |")
    framed = int(info["images"]["rows_with_image"])
    if images > plain:
        rate = framed / (images - plain)
        print(f"the frames alone: {framed} frames in {images - plain:.1f} s, {rate:.0f} rows/s; "
              f"the per-row mcap_ros2 + Pillow script: {script:.0f} rows/s "
              f"({rate / script:.1f}x)")
    else:
        print(f"the frames cost less than the noise; the per-row script: {script:.0f} rows/s")


if __name__ == "__main__":
    main()
