"""``anchortools.defaults`` (what the CLI shows and passes) agrees with the stages: the same
sets of choices, the same default values."""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

import pytest

from anchortools import defaults as d

SHAPE = {"num_anchors": 8, "steps": 10, "history_steps": 4, "max_agents": 4, "agent_features": 6}


def _default(fn: Callable[..., Any], name: str) -> Any:
    return inspect.signature(fn).parameters[name].default


def test_the_choice_sets_are_the_stages() -> None:
    from anchortools.anchors.codebook import METHODS
    from anchortools.anchors.io import FIT_SPLITS
    from anchortools.dataset.frames import FRAMES
    from anchortools.drive.pipeline import PLANNERS
    from anchortools.ingest.detect import FORMATS
    from anchortools.ingest.presets import TABLE_PRESETS
    from anchortools.model import config as mc
    from anchortools.normalize.split import DEFAULT_FRACTIONS, SPLITS

    assert d.CODEBOOK_METHODS == METHODS and d.FIT_SPLITS == FIT_SPLITS
    assert d.EXPORT_FRAMES == FRAMES and d.DRIVE_PLANNERS == PLANNERS
    assert d.LOG_FORMATS == FORMATS and d.TABLE_PRESETS == TABLE_PRESETS
    assert d.SPLITS == SPLITS and d.DEFAULT_SPLIT == DEFAULT_FRACTIONS
    assert (d.DECISIONS, d.FLOWS, d.FLOW_SPACES, d.BACKBONES) == (
        mc.DECISIONS, mc.FLOWS, mc.FLOW_SPACES, mc.BACKBONES)


def test_flow_supervisions_and_selections_are_what_model_config_accepts() -> None:
    from anchortools.model.config import ModelConfig

    for name, allowed in (("flow_supervision", d.FLOW_SUPERVISIONS),
                          ("selection", d.SELECTIONS)):
        for v in allowed:
            assert getattr(ModelConfig(**SHAPE, **{name: v}), name) == v
        with pytest.raises(ValueError):
            ModelConfig(**SHAPE, **{name: "not-a-choice"})


def test_time_units_are_the_table_readers() -> None:
    from anchortools.ingest import presets

    assert tuple(presets._TIME_FACTORS) == d.TIME_UNITS


def test_default_values_are_the_stages() -> None:
    from anchortools.anchors.codebook import build_codebook
    from anchortools.anchors.residuals import build_residual_stats
    from anchortools.anchors.soft_targets import build_soft_targets
    from anchortools.dataset.build import DatasetConfig, make_dataset
    from anchortools.drive.pipeline import drive
    from anchortools.evaluate.compare import compare
    from anchortools.evaluate.run import evaluate
    from anchortools.ingest.clean import CleanOptions
    from anchortools.model.config import ModelConfig

    assert _default(build_codebook, "n_init") == d.DEFAULT_N_INIT
    assert _default(build_codebook, "fit_split") == d.DEFAULT_FIT_SPLIT
    assert _default(build_codebook, "method") == d.DEFAULT_CODEBOOK_METHOD
    assert _default(build_residual_stats, "min_count") == d.DEFAULT_MIN_COUNT
    assert _default(build_soft_targets, "top_n") == d.DEFAULT_TOP_N
    assert _default(build_soft_targets, "gamma") == d.DEFAULT_GAMMA
    ds = DatasetConfig()
    for name, value in (("max_agents", d.DEFAULT_MAX_AGENTS), ("top_n", d.DEFAULT_TOP_N),
                        ("gamma", d.DEFAULT_GAMMA), ("frame", d.DEFAULT_FRAME),
                        ("speed_limit_kmh", d.DEFAULT_SPEED_LIMIT_KMH)):
        assert getattr(ds, name) == value, name
    assert _default(make_dataset, "config") is None  # no config: DatasetConfig()
    for name, value in (("split", d.DEFAULT_EVAL_SPLIT), ("flow_steps", d.DEFAULT_FLOW_STEPS),
                        ("batch_size", d.DEFAULT_EVAL_BATCH_SIZE), ("device", d.DEFAULT_DEVICE),
                        ("spread_samples", d.DEFAULT_SPREAD_SAMPLES),
                        ("latency_frames", d.DEFAULT_LATENCY_FRAMES)):
        assert _default(evaluate, name) == value, name
    for name, value in (("episodes", d.DEFAULT_DRIVE_EPISODES), ("seed", d.DEFAULT_DRIVE_SEED),
                        ("plan_hz", d.DEFAULT_PLAN_HZ), ("flow_steps", d.DEFAULT_FLOW_STEPS),
                        ("device", d.DEFAULT_DEVICE)):
        assert _default(drive, name) == value, name
    assert _default(compare, "bootstrap") == d.DEFAULT_BOOTSTRAP
    assert CleanOptions().max_gap_s == d.DEFAULT_MAX_GAP_S
    m = ModelConfig(**SHAPE)
    assert (m.hidden, m.flow_steps, m.noise_scale) == (
        d.DEFAULT_HIDDEN, d.DEFAULT_FLOW_STEPS, d.DEFAULT_NOISE_SCALE)
    assert (m.decision, m.flow, m.backbone, m.flow_space, m.flow_supervision, m.selection) == (
        d.DEFAULT_DECISION, d.DEFAULT_FLOW, d.DEFAULT_BACKBONE, d.DEFAULT_FLOW_SPACE,
        d.DEFAULT_FLOW_SUPERVISION, d.DEFAULT_SELECTION)
    from anchortools.train.config import TrainConfig

    assert TrainConfig().device == d.DEFAULT_DEVICE


@pytest.mark.parametrize(("args", "option", "listed"), [
    (["ingest", "x", "-o", "y", "--on-error", "maybe"], "--on-error", "fail|skip"),
    (["ingest", "x", "-o", "y", "--format", "mp4"], "--format", "auto|mcap|"),
    (["build-codebook", "x", "-o", "y", "--method", "faiss"], "--method", "lloyd|minibatch"),
    (["residual-stats", "x", "--codebook", "c", "-o", "y", "--fit-split", "val"], "--fit-split",
     "train|all"),
    (["make-dataset", "x", "--codebook", "c", "-o", "y", "--frame", "ned"], "--frame",
     "rep103|carla"),
    (["train", "x", "-o", "y", "--decision", "vote"], "--decision", "ar|query|none"),
    (["train", "x", "-o", "y", "--flow-space", "polar"], "--flow-space", "principal|coordinate"),
    (["train", "x", "-o", "y", "--device", "tpu"], "--device", "cpu|cuda"),
    (["eval", "x", "--dataset", "d", "-o", "y", "--split", "dev"], "--split", "train|val|test"),
    (["drive", "-o", "y", "--planner", "pid"], "--planner", "run|expert|idm|constant-velocity"),
    (["drive", "-o", "y", "--scenario", "parking"], "--scenario", "all|highway|"),
])
def test_a_value_outside_a_fixed_set_is_refused_by_the_parser(args: list[str], option: str,
                                                               listed: str) -> None:
    """Exit 2 before any stage runs, naming the option; the command's --help lists the set."""
    from typer.testing import CliRunner

    from anchortools.cli.main import app

    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2 and option in res.stderr, res.output
    helptext = CliRunner().invoke(app, [args[0], "--help"], env={"COLUMNS": "300"}).stdout
    assert listed in helptext
