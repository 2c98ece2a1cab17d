"""Dataset rows to ``SPLIT/part-N.parquet`` files."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

__all__ = ["SplitWriter", "fixed_list_array"]


class SplitWriter:
    """Rolling ``SPLIT/part-N.parquet`` writers."""

    def __init__(self, root: Path, schema: pa.Schema, rows_per_part: int) -> None:
        self.root, self.schema, self.rows_per_part = root, schema, rows_per_part
        self.writers: dict[str, pq.ParquetWriter] = {}
        self.rows: Counter[str] = Counter()
        self.parts: Counter[str] = Counter()
        self.in_part: Counter[str] = Counter()

    def write(self, split: str, table: pa.Table) -> None:
        start = 0
        while start < table.num_rows:
            if split not in self.writers or self.in_part[split] >= self.rows_per_part:
                if split in self.writers:
                    self.writers[split].close()
                d = self.root / split
                d.mkdir(parents=True, exist_ok=True)
                path = d / f"part-{self.parts[split]}.parquet"
                self.writers[split] = pq.ParquetWriter(path, self.schema, compression="zstd")
                self.parts[split] += 1
                self.in_part[split] = 0
            take = min(table.num_rows - start, self.rows_per_part - self.in_part[split])
            self.writers[split].write_table(table.slice(start, take))
            self.in_part[split] += take
            self.rows[split] += take
            start += take

    def close(self) -> None:
        for w in self.writers.values():
            w.close()


def fixed_list_array(arr: np.ndarray, t: pa.DataType = pa.float32()) -> pa.Array:
    """An ``(n, ...)`` array as a fixed-size-list column of ``t`` (one list per row)."""
    arr = np.ascontiguousarray(arr)
    n = arr.shape[0]
    width = int(np.prod(arr.shape[1:])) if arr.ndim > 1 else 1
    flat = pa.array(arr.reshape(-1).astype(t.to_pandas_dtype()), type=t)
    return pa.FixedSizeListArray.from_arrays(flat, width) if n or width else flat
