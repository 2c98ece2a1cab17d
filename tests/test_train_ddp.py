"""The DDP path on CPU: 2 processes (gloo) spawned with torch.multiprocessing."""

from __future__ import annotations

import json
import math
import os
import socket
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

from anchortools.anchors.residuals import build_residual_stats
from anchortools.dataset.build import make_dataset
from anchortools.testing.stores import write_synthetic_codebook, write_synthetic_stores

TINY = {"hidden": 32, "layers": 1, "heads": 2, "darf_layers": 1, "top_m": 4,
        "max_prompt_tokens": 48}


def _worker(rank: int, root: str, port: int) -> None:
    from anchortools.train.config import TrainConfig
    from anchortools.train.loop import train

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE="2",
                      RANK=str(rank), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    r = Path(root)
    cfg = TrainConfig(stage1_epochs=1, stage2_epochs=1, batch_size=16, model=dict(TINY))
    s = train(r / "ds", r / "cb", r / "run", cfg, residuals=r / "res", progress=False)
    (r / f"rank{rank}.json").write_text(json.dumps({"step": s["step"],
                                                    "world": s["world_size"]}))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.skipif(not torch.distributed.is_gloo_available(), reason="no gloo backend")
def test_ddp_two_processes_gloo(tmp_path: Path) -> None:
    write_synthetic_stores(tmp_path, n_logs=4, duration_s=12.0, sample_every=6, seed=3)
    write_synthetic_codebook(tmp_path / "cb", k=48)
    info = make_dataset(tmp_path / "samples", tmp_path / "cb", tmp_path / "ds",
                        logs_dir=tmp_path / "logs", seed=0)
    build_residual_stats(tmp_path / "samples", tmp_path / "cb", tmp_path / "res")
    mp.spawn(_worker, args=(str(tmp_path), _free_port()), nprocs=2, join=True)
    n = info["splits"]["train"]["rows"]
    per_rank_steps = math.ceil(math.ceil(n / 2) / 16)  # DistributedSampler pads to even
    for rank in (0, 1):
        got = json.loads((tmp_path / f"rank{rank}.json").read_text())
        assert got == {"step": 2 * per_rank_steps, "world": 2}
    man = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert man["parameters"]["world_size"] == 2 and man["complete"]
    assert (tmp_path / "run" / "checkpoints" / "last" / "model.safetensors").is_file()


@pytest.mark.skipif(not torch.distributed.is_gloo_available(), reason="no gloo backend")
def test_torchrun_cli_prints_one_json_document(tmp_path: Path) -> None:
    """``torchrun --nproc_per_node 2 anchortools train ... --json``: one summary on stdout (rank
    0's), not one per process, and no progress output from rank 1."""
    import subprocess
    import sys

    write_synthetic_stores(tmp_path, n_logs=4, duration_s=12.0, sample_every=6, seed=3)
    write_synthetic_codebook(tmp_path / "cb", k=48)
    make_dataset(tmp_path / "samples", tmp_path / "cb", tmp_path / "ds",
                 logs_dir=tmp_path / "logs", seed=0)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           f"--master_port={_free_port()}", "-m", "anchortools.cli.main", "train",
           str(tmp_path / "ds"), "-o", str(tmp_path / "run"), "--hidden", "32",
           "--stage1-epochs", "1", "--stage2-epochs", "1", "--batch-size", "16", "--json"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout)  # exactly one document: a second would not parse
    assert summary["world_size"] == 2 and summary["epochs"] == 2
