"""Defaults shared by the library and the CLI, in a module that imports nothing heavy (the
CLI reads them to build its options before any stage's code is imported).

The fixed sets of choices and the default values below are the ones the stages check and use;
where a stage still spells a value itself, ``tests/test_cli_defaults.py`` checks that both
agree."""

from __future__ import annotations

__all__ = [
    "AUGMENTATIONS",
    "BACKBONES",
    "CODEBOOK_METHODS",
    "DECISIONS",
    "DEFAULT_BACKBONE",
    "DEFAULT_BOOTSTRAP",
    "DEFAULT_CODEBOOK_METHOD",
    "DEFAULT_DECISION",
    "DEFAULT_DEVICE",
    "DEFAULT_DRIVE_EPISODES",
    "DEFAULT_DRIVE_SEED",
    "DEFAULT_EVAL_BATCH_SIZE",
    "DEFAULT_EVAL_SPLIT",
    "DEFAULT_FIT_SPLIT",
    "DEFAULT_FLOW",
    "DEFAULT_FLOW_SPACE",
    "DEFAULT_FLOW_STEPS",
    "DEFAULT_FLOW_SUPERVISION",
    "DEFAULT_FRAME",
    "DEFAULT_GAMMA",
    "DEFAULT_HIDDEN",
    "DEFAULT_HISTORY_FRAMES",
    "DEFAULT_IMAGE_QUALITY",
    "DEFAULT_IMAGE_SIZE",
    "DEFAULT_LATENCY_FRAMES",
    "DEFAULT_MAX_AGENTS",
    "DEFAULT_MAX_GAP_S",
    "DEFAULT_MIN_COUNT",
    "DEFAULT_NOISE_SCALE",
    "DEFAULT_N_INIT",
    "DEFAULT_ON_MISSING_IMAGE",
    "DEFAULT_PLAN_HZ",
    "DEFAULT_SCENE",
    "DEFAULT_SELECTION",
    "DEFAULT_SHIFT_FRACTION",
    "DEFAULT_SHIFT_MAX_DEG",
    "DEFAULT_SHIFT_MAX_M",
    "DEFAULT_SPEED_LIMIT_KMH",
    "DEFAULT_SPLIT",
    "DEFAULT_SPREAD_SAMPLES",
    "DEFAULT_TOP_N",
    "DEFAULT_VISION",
    "DRIVE_PLANNERS",
    "EXPORT_FRAMES",
    "FIT_SPLITS",
    "FLOWS",
    "FLOW_SPACES",
    "FLOW_SUPERVISIONS",
    "IMAGE_ENCODINGS",
    "LOG_FORMATS",
    "LOG_TARGETS",
    "MISSING_IMAGE",
    "SCENES",
    "SELECTIONS",
    "SPLITS",
    "TABLE_PRESETS",
    "TIME_UNITS",
    "VISIONS",
]

#: Nearest anchors sharing the paper's soft target (top-N).
DEFAULT_TOP_N = 8
#: Temperature in metres: an anchor ``gamma`` metres farther than the nearest one gets
#: ``1/e`` of its weight (see docs/anchors.md for how this was chosen).
DEFAULT_GAMMA = 0.5

# ingest
#: Log formats ``ingest --format`` reads (besides ``auto``, by content).
LOG_FORMATS = ("mcap", "ros1", "ros2", "parquet", "csv", "feather", "kitti", "comma2k19")
#: Column presets of the table reader.
TABLE_PRESETS = ("store", "av2-scenario", "av2-city-se3", "interaction", "euroc")
#: Units of a mapped time column.
TIME_UNITS = ("ns", "us", "ms", "s")
#: A log is split where a step exceeds max(this, 5 x the median step), seconds.
DEFAULT_MAX_GAP_S = 0.5

# normalize
#: The splits of a sample store, by log.
SPLITS = ("train", "val", "test")
#: Fractions of the logs for train, val and test.
DEFAULT_SPLIT = (0.8, 0.1, 0.1)

# build-codebook, residual-stats
#: k-means: in memory (``lloyd``) or streaming the parquet files (``minibatch``).
CODEBOOK_METHODS = ("lloyd", "minibatch")
#: The logs a codebook or the residual statistics are fitted on.
FIT_SPLITS = ("train", "all")
#: k-means++ + warm-start runs of a codebook fit; the best is kept.
DEFAULT_N_INIT = 12
#: Anchors with fewer samples are listed as thin by residual-stats.
DEFAULT_MIN_COUNT = 10
DEFAULT_CODEBOOK_METHOD = "lloyd"
DEFAULT_FIT_SPLIT = "train"

# make-dataset
#: Export frames: ``rep103`` (x forward, y left) or ``carla`` (y right).
EXPORT_FRAMES = ("rep103", "carla")
#: Nearest agents kept per row.
DEFAULT_MAX_AGENTS = 16
#: A dream faster than this (km/h) is unsafe.
DEFAULT_SPEED_LIMIT_KMH = 130.0
DEFAULT_FRAME = "rep103"

# the model (``ModelConfig``)
#: DAAR decision heads: autoregressive anchor tokens, a learnable query, or none.
DECISIONS = ("ar", "query", "none")
#: DARF formulations: residual flow (the paper), full-trajectory flow, deterministic.
FLOWS = ("residual", "full", "deterministic")
#: The flow's unit space: principal shapes of its target, or each waypoint coordinate alone.
FLOW_SPACES = ("principal", "coordinate")
#: Backbones behind one interface.
BACKBONES = ("small", "hf")
#: The flow loss: on the matched anchor (the paper) or every top-M candidate's residual.
FLOW_SUPERVISIONS = ("matched", "topm")
#: The final candidate: DARF's confidence (the paper) or confidence x decision.
SELECTIONS = ("confidence", "joint")
#: What reads the camera frames: nothing, a small convolutional stem (trains on a CPU), or
#: the vision tower of a local Hugging Face model.
VISIONS = ("none", "patch", "hf")
#: The agent-list scene tokens: kept (``agents``) or dropped (``none``).
SCENES = ("agents", "none")
#: Width of the small backbone and DARF.
DEFAULT_HIDDEN = 128
#: Euler steps of DARF at inference.
DEFAULT_FLOW_STEPS = 2
#: Flow start z0 = noise_scale * eps at inference (the paper: 1).
DEFAULT_NOISE_SCALE = 1.0
DEFAULT_DECISION = "ar"
DEFAULT_FLOW = "residual"
DEFAULT_BACKBONE = "small"
DEFAULT_FLOW_SPACE = "principal"
DEFAULT_FLOW_SUPERVISION = "topm"
DEFAULT_SELECTION = "confidence"
DEFAULT_VISION = "none"
DEFAULT_SCENE = "agents"

# eval, drive
#: Where eval and drive run the model (``TrainConfig.device`` for training).
DEFAULT_DEVICE = "cpu"
#: The split eval predicts.
DEFAULT_EVAL_SPLIT = "test"
#: Rows per batch of eval's predictions.
DEFAULT_EVAL_BATCH_SIZE = 64
#: Flow samples per row for DARF's sample spread.
DEFAULT_SPREAD_SAMPLES = 8
#: Rows predicted one at a time for the latency per frame.
DEFAULT_LATENCY_FRAMES = 32

# drive, compare
#: Drivers ``drive --planner`` takes: a trained run or a reference driver.
DRIVE_PLANNERS = ("run", "expert", "idm", "constant-velocity")
#: Episodes per driver.
DEFAULT_DRIVE_EPISODES = 16
#: The first drive episode's seed (held out from the simulated training corpus).
DEFAULT_DRIVE_SEED = 1000
#: Replanning rate of a run, Hz.
DEFAULT_PLAN_HZ = 10
#: Bootstrap resamples of compare's paired tests.
DEFAULT_BOOTSTRAP = 2000

# make-dataset --augment
#: Augmentations ``make-dataset --augment`` takes.
AUGMENTATIONS = ("shift",)
#: Share of a training log's moving samples that get a recovery row.
DEFAULT_SHIFT_FRACTION = 0.5
#: Largest lateral shift of a recovery row, metres.
DEFAULT_SHIFT_MAX_M = 1.5
#: Largest rotation of a recovery row, degrees.
DEFAULT_SHIFT_MAX_DEG = 3.0

# make-dataset --images
#: What ``--on-missing-image`` does with a row whose frame is missing or unreadable.
MISSING_IMAGE = ("drop", "blank")
DEFAULT_ON_MISSING_IMAGE = "drop"
#: Stored frame size, WIDTHxHEIGHT.
DEFAULT_IMAGE_SIZE = "224x224"
#: Encodings a dataset stores its frames in.
IMAGE_ENCODINGS = ("jpeg", "png")
DEFAULT_IMAGE_QUALITY = 90
#: Previous frames stored with each row.
DEFAULT_HISTORY_FRAMES = 0

# train --log
#: Where ``train --log`` also writes the metrics (besides RUN/metrics.jsonl).
LOG_TARGETS = ("tensorboard",)
