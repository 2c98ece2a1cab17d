"""train never loses a run nor says something untrue: the old run stays until the new one has a
checkpoint, an interrupt says what is on disk, one writer per run, and --resume refuses flags
that change the model or the data order (tiny model, synthetic data, CPU)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

import anchortools.train.loop as loop
from anchortools.anchors.residuals import build_residual_stats
from anchortools.cli.main import app
from anchortools.dataset.build import make_dataset
from anchortools.errors import InputError, Interrupted
from anchortools.store import OutputLock, file_sha256
from anchortools.testing.stores import write_synthetic_codebook, write_synthetic_stores
from anchortools.train.config import TrainConfig
from anchortools.train.loop import train

REPO = Path(__file__).resolve().parents[1]
TINY = {"hidden": 32, "layers": 1, "heads": 2, "darf_layers": 1, "top_m": 4,
        "max_prompt_tokens": 48}
runner = CliRunner()


def tiny_cfg(e1: int, e2: int, **kw) -> TrainConfig:
    model = {**TINY, **kw.pop("model", {})}
    return TrainConfig(**{"stage1_epochs": e1, "stage2_epochs": e2, "batch_size": 16,
                          "lr": 3e-3, "model": model, **kw})


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("train_safety")
    write_synthetic_stores(root, n_logs=3, duration_s=10.0, sample_every=6, seed=2)
    write_synthetic_codebook(root / "cb", k=32)
    make_dataset(root / "samples", root / "cb", root / "ds", logs_dir=root / "logs", seed=0)
    build_residual_stats(root / "samples", root / "cb", root / "res")
    return {"ds": root / "ds", "cb": root / "cb", "res": root / "res"}


def _train(data: dict[str, Path], out: Path, cfg: TrainConfig, **kw) -> dict:
    return train(data["ds"], data["cb"], out, cfg, residuals=data["res"], progress=False, **kw)


def _tree(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): file_sha256(p) for p in sorted(folder.rglob("*"))
            if p.is_file()}


def _weights(run_dir: Path) -> dict[str, torch.Tensor]:
    return load_file(str(run_dir / "checkpoints" / "last" / "model.safetensors"))


@pytest.fixture(scope="module")
def old_run(data: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("old") / "run"
    _train(data, out, tiny_cfg(1, 1))
    return out


def test_overwrite_keeps_the_old_run_until_the_first_checkpoint(
    data: dict[str, Path], old_run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    run = tmp_path / "run"
    shutil.copytree(old_run, run)
    before = _tree(run)
    seen: list[tuple[bool, int]] = []
    real_validate = loop._validate

    def failing(*args, **kw):  # epoch 1 has trained; its checkpoint is not written yet
        seen.append(((run / "checkpoints/last/state.json").is_file(),
                     len(list(tmp_path.glob(".run.tmp-*")))))
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(loop, "_validate", failing)
    with pytest.raises(RuntimeError, match="disk on fire"):
        _train(data, run, tiny_cfg(1, 1, seed=5), overwrite=True)
    assert seen == [(True, 1)]  # during epoch 1: the old run in place, the new one beside it
    assert _tree(run) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]

    def interrupt(*args, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(loop, "_validate", interrupt)
    with pytest.raises(Interrupted) as exc:
        _train(data, run, tiny_cfg(1, 1, seed=5), overwrite=True)
    assert exc.value.left == f"nothing was written ({run} is as it was)"
    assert _tree(run) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]

    monkeypatch.setattr(loop, "_validate", real_validate)
    _train(data, run, tiny_cfg(1, 1, seed=5), overwrite=True)
    state = json.loads((run / "checkpoints/last/state.json").read_text())
    assert state["train_config"]["seed"] == 5 and state["epochs_done"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_a_new_run_interrupted_before_its_checkpoint_leaves_nothing(
    data: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def interrupt(*args, **kw):
        raise Interrupted(signal.SIGTERM)

    monkeypatch.setattr(loop, "_validate", interrupt)
    with pytest.raises(Interrupted) as exc:
        _train(data, tmp_path / "run", tiny_cfg(1, 1))
    assert exc.value.signum == signal.SIGTERM and exc.value.left == "nothing was written"
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(InputError, match="nothing to train"):
        _train(data, tmp_path / "run", tiny_cfg(0, 0))
    with pytest.raises(InputError, match="no run to resume"):
        _train(data, tmp_path / "new" / "run", tiny_cfg(1, 1), resume=True)
    assert list(tmp_path.iterdir()) == []


def test_interrupt_after_a_checkpoint_says_resume_and_resume_is_exact(
    data: dict[str, Path], old_run: Path, tmp_path: Path
) -> None:
    run = tmp_path / "run"

    def stop(rec: dict) -> None:
        raise KeyboardInterrupt

    with pytest.raises(Interrupted) as exc:
        _train(data, run, tiny_cfg(1, 1), on_epoch=stop)
    assert exc.value.left == (f"{run} holds a checkpoint after epoch 1 of 2; "
                              "continue with --resume")
    man = json.loads((run / "manifest.json").read_text())
    assert man["kind"] == "run" and not man["complete"] and len(man["epochs"]) == 1
    summary = train(data["ds"], data["cb"], run, tiny_cfg(1, 1), resume=True, progress=False)
    assert summary["epochs"] == 2
    w_old, w_new = _weights(old_run), _weights(run)  # old_run: the same config, uninterrupted
    assert w_old.keys() == w_new.keys() and all(torch.equal(w_old[k], w_new[k]) for k in w_old)


def test_one_writer_per_run(data: dict[str, Path], old_run: Path, tmp_path: Path) -> None:
    before = _tree(old_run)
    with OutputLock(old_run):
        with pytest.raises(InputError, match=rf"another anchortools run \(pid {os.getpid()}\)"):
            train(data["ds"], data["cb"], old_run, tiny_cfg(1, 2), resume=True, progress=False)
        with pytest.raises(InputError, match="another anchortools run"):
            _train(data, old_run, tiny_cfg(1, 1), overwrite=True)
    assert _tree(old_run) == before


@pytest.mark.parametrize("cfg, message", [
    (tiny_cfg(1, 1, lr=1e-3), "--lr 0.001 differs from the run's 0.003"),
    (tiny_cfg(1, 1, batch_size=8), "--batch-size 8 differs from the run's 16"),
    (tiny_cfg(1, 1, seed=3), "--seed 3 differs from the run's 0"),
    (tiny_cfg(1, 1, grad_clip=0.5), "--grad-clip 0.5 differs from the run's 1.0"),
    (tiny_cfg(1, 1, model={"hidden": 16}), "--hidden 16 differs from the run's 32"),
    (tiny_cfg(1, 1, model={"decision": "query"}), "--decision 'query' differs from the run's "
                                                  "'ar'"),
    (tiny_cfg(1, 0), "--stage2-epochs 0 is less than the run's 1"),
    (tiny_cfg(2, 1), "--stage1-epochs 2 differs from the run's 1, and stage 2 has begun"),
])
def test_resume_refuses_a_flag_that_changes_the_model_or_the_data_order(
    data: dict[str, Path], old_run: Path, cfg: TrainConfig, message: str
) -> None:
    before = _tree(old_run)
    with pytest.raises(InputError, match="state.json: " + message.replace("(", r"\(")
                       .replace(")", r"\)").replace("+", r"\+").replace(".", r"\.")):
        train(data["ds"], data["cb"], old_run, cfg, resume=True, progress=False)
    assert _tree(old_run) == before


def test_cli_resume_checks_given_flags_and_records_each_epoch(
    data: dict[str, Path], tmp_path: Path
) -> None:
    run = tmp_path / "run"
    base = ["train", str(data["ds"]), "--codebook", str(data["cb"]), "-o", str(run)]
    res = runner.invoke(app, [*base, "--residuals", str(data["res"]), "--hidden", "32",
                              "--stage1-epochs", "1", "--stage2-epochs", "1", "--lr", "0.003"])
    assert res.exit_code == 0, res.output
    before = _tree(run)
    res = runner.invoke(app, [*base, "--resume", "--hidden", "64"])
    assert res.exit_code == 2
    assert res.stderr.strip().splitlines() == [
        f"error: {run / 'checkpoints/last/state.json'}: --hidden 64 differs from the run's 32; "
        "cannot resume with another model"]
    res = runner.invoke(app, [*base, "--resume", "--lr", "0.0003"])
    assert res.exit_code == 2 and "--lr 0.0003 differs from the run's 0.003" in res.stderr
    res = runner.invoke(app, [*base, "--resume", "--stage1-epochs", "2"])
    assert res.exit_code == 2 and "stage 2 has begun" in res.stderr
    assert _tree(run) == before
    # flags not given keep the run's values (not the CLI defaults); epoch counts may grow
    res = runner.invoke(app, [*base, "--resume", "--stage2-epochs", "2", "--device", "cpu",
                              "--json"])
    assert res.exit_code == 0, res.output
    man = json.loads((run / "manifest.json").read_text())
    used = [e["config"] for e in man["epochs"]]
    assert [u["stage2_epochs"] for u in used] == [1, 1, 2]
    assert {u["lr"] for u in used} == {0.003} and {u["batch_size"] for u in used} == {32}
    assert man["parameters"]["model"]["hidden"] == 32 and man["complete"]


@pytest.mark.parametrize("sig, code, word", [(signal.SIGTERM, 143, "terminated"),
                                             (signal.SIGINT, 130, "interrupted")])
def test_a_signal_during_training_says_what_is_on_disk_and_resume_accepts_it(
        data: dict[str, Path], tmp_path: Path, sig: int, code: int, word: str) -> None:
    """SIGTERM, and Ctrl-C (SIGINT), after the first checkpoint: one line naming what is on
    disk, and ``--resume`` accepts the folder (it trains on to the end)."""
    run = tmp_path / "run"
    args = ["train", str(data["ds"]), "--codebook", str(data["cb"]), "-o", str(run),
            "--hidden", "32", "--stage1-epochs", "1", "--stage2-epochs", "40",
            "--batch-size", "8"]
    p = subprocess.Popen([sys.executable, "-c", "from anchortools.cli.main import app; app()",
                          *args], env={**os.environ, "PYTHONPATH": str(REPO)},
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    state = run / "checkpoints" / "last" / "state.json"
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and p.poll() is None and not state.is_file():
        time.sleep(0.05)
    assert p.poll() is None and state.is_file()
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    assert p.returncode == code, err
    done = json.loads(state.read_text())["epochs_done"]
    assert 1 <= done < 41
    assert err.strip().splitlines() == [
        f"error: {word}; {run} holds a checkpoint after epoch {done} of 41; "
        "continue with --resume"]
    assert sorted(p_.name for p_ in tmp_path.iterdir()) == ["run"]
    assert not list((run / "checkpoints").glob(".last.*"))
    # the folder resumes: a shorter stage 2 is refused by name, the same counts are accepted
    res = CliRunner().invoke(app, [*args, "--resume", "--stage2-epochs", "1"])
    assert res.exit_code == 2 and "--stage2-epochs 1 is less than" in res.stderr, res.output
    res = CliRunner().invoke(app, [*args, "--resume", "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["epochs"] == 41
