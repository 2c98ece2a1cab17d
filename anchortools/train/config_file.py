"""``train --config FILE``: a run's settings in a TOML or JSON file, and the resolved settings
every run saves beside its manifest in the same format (``RUN/config.toml`` or
``RUN/config.json``), so ``anchortools train DATASET -o RUN2 --config RUN/config.toml`` repeats
a run.

The file holds :class:`~anchortools.train.config.TrainConfig` fields at the top level and
ModelConfig overrides under ``[model]``::

    stage1_epochs = 5
    stage2_epochs = 5
    lr = 1e-3
    seed = 1

    [model]
    decision = "ar"
    flow = "residual"
    hidden = 128

Flags given on the command line win over the file. Unknown keys are errors (a typo must not
train the default silently). The dataset fixes K, T, H, A and F, so those are not settable.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import fields
from pathlib import Path
from typing import Any

from anchortools.errors import InputError
from anchortools.model.config import ModelConfig
from anchortools.train.config import TrainConfig

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - the same parser, packaged before 3.11
    import tomli as tomllib

__all__ = ["CONFIG_FORMATS", "config_format", "config_path", "read_config_file",
           "write_config_file"]

#: File formats, by suffix.
CONFIG_FORMATS = ("toml", "json")
#: ModelConfig fields the dataset sets.
_SHAPE_FIELDS = frozenset({"num_anchors", "steps", "history_steps", "max_agents",
                           "agent_features", "dt"})


def config_format(path: Path) -> str:
    """``toml`` or ``json``, by the file's suffix (InputError otherwise)."""
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in CONFIG_FORMATS:
        raise InputError(path, f"a config file ends in .toml or .json, not {path.suffix!r}")
    return fmt


def read_config_file(path: str | Path) -> dict[str, Any]:
    """The settings of ``path`` as ``TrainConfig`` keyword arguments (``model`` a dict).

    Raises:
        InputError: unreadable, not TOML/JSON, not a table, an unknown key or a model shape key.
    """
    path = Path(path)
    fmt = config_format(path)
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise InputError(path, f"cannot read the config file: {err.strerror or err}") from None
    try:
        data = tomllib.loads(raw.decode("utf-8")) if fmt == "toml" else json.loads(raw)
    except (UnicodeDecodeError, tomllib.TOMLDecodeError, json.JSONDecodeError) as err:
        raise InputError(path, f"not valid {fmt.upper()}: {err}") from None
    if not isinstance(data, dict):
        raise InputError(path, "the config must be a table of settings")
    known = {f.name for f in fields(TrainConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise InputError(path, f"unknown setting {unknown[0]!r} (settings: "
                               f"{', '.join(sorted(known))})")
    model = data.get("model", {})
    if not isinstance(model, dict):
        raise InputError(path, "'model' must be a table of ModelConfig settings")
    model_known = {f.name for f in fields(ModelConfig)} - _SHAPE_FIELDS
    bad = sorted(set(model) - model_known)
    if bad:
        why = ("is set by the dataset" if bad[0] in _SHAPE_FIELDS
               else "is not a model setting")
        raise InputError(path, f"model.{bad[0]} {why}")
    return {**data, "model": dict(model)}


def _drop_none(d: dict[str, Any]) -> dict[str, Any]:
    return {k: (_drop_none(v) if isinstance(v, dict) else v) for k, v in d.items()
            if v is not None}


def config_path(run_dir: str | Path) -> Path | None:
    """The run's saved config file, if it has one."""
    for fmt in CONFIG_FORMATS:
        p = Path(run_dir) / f"config.{fmt}"
        if p.is_file():
            return p
    return None


def write_config_file(path: str | Path, cfg: TrainConfig) -> Path:
    """Write ``cfg`` resolved (every field; unset ones, which TOML cannot hold, left out) to
    ``path`` (format by suffix), atomically."""
    import tomli_w

    path = Path(path)
    fmt = config_format(path)
    d = _drop_none(cfg.to_dict())
    text = (tomli_w.dumps(d) if fmt == "toml"
            else json.dumps(d, indent=2, sort_keys=True) + "\n")
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path
