"""Read and cross-check a run's inputs: dataset ``info.json``, codebook, residual statistics.

``model_shape`` turns them into the ModelConfig fields that come from the data (K, T, H, A, F,
flow scales); the anchors come back in the dataset's export frame (mirrored for ``carla``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from anchortools.anchors.codebook import load_codebook
from anchortools.dataset.frames import points_to_frame
from anchortools.dataset.inputs import read_residual_scales
from anchortools.dataset.reader import read_info
from anchortools.errors import InputError
from anchortools.store import file_sha256

__all__ = ["RunInputs", "read_inputs"]


@dataclass
class RunInputs:
    """Everything a run needs from its input folders."""

    dataset_dir: Path
    info: dict[str, Any]
    info_sha256: str
    codebook_dir: Path
    codebook_sha256: str
    anchors: np.ndarray  # (K, T, 2) float32, in the dataset's frame
    labels: list[str]
    dt: float
    residuals_path: Path | None
    residuals: dict[str, Any] | None

    def model_shape(self) -> dict[str, Any]:
        """ModelConfig fields fixed by the data."""
        spec = self.info["spec"]
        out: dict[str, Any] = {
            "num_anchors": int(self.anchors.shape[0]),
            "steps": int(spec["steps"]),
            "history_steps": int(spec["history_steps"]),
            "max_agents": int(self.info["max_agents"]),
            "agent_features": len(self.info["agent_features"]),
            "dt": float(spec["dt"]),
        }
        if self.residuals is not None:
            scales = self.residuals.get("scales", {})
            out["residual_scale"] = float(scales["residual_std"])
            out["full_scale"] = float(scales["full_std"])
        return out

    def image_shape(self, vision: str) -> dict[str, Any]:
        """ModelConfig fields fixed by the dataset's camera frames (``image_size``,
        ``history_frames``) for a model with ``vision``.

        Raises:
            InputError: the dataset has no images (made without ``make-dataset --images``).
        """
        spec = self.info.get("images")
        spec = spec if isinstance(spec, dict) else {}
        size = spec.get("size")
        if not isinstance(size, list) or len(size) != 2:
            raise InputError(self.dataset_dir, f"has no camera images (info.json has no "
                             f"images.size): --vision {vision} needs a dataset made with "
                             "make-dataset --images")
        return {"image_size": [int(size[0]), int(size[1])],
                "history_frames": int(spec.get("history_frames") or 0)}

    def hashes(self) -> dict[str, Any]:
        """Input paths and content hashes for manifests."""
        d: dict[str, Any] = {
            "dataset": {"path": str(self.dataset_dir), "info_sha256": self.info_sha256},
            "codebook": {"path": str(self.codebook_dir), "anchors_sha256": self.codebook_sha256},
        }
        if self.residuals_path is not None:
            d["residuals"] = {
                "path": str(self.residuals_path),
                "residuals_json_sha256": file_sha256(self.residuals_path),
            }
        return d


def read_inputs(
    dataset_dir: str | Path, codebook_dir: str | Path | None = None,
    residuals: str | Path | None = None
) -> RunInputs:
    """Read the dataset info, the codebook (by default the copy the dataset carries,
    ``DATASET/codebook/``) and the residual scales (by default those the dataset carries,
    ``info.json`` ``residuals``, where it was made with ``make-dataset --residuals``; else
    ``residuals``' ``residuals.json``; else none), and check that they belong together (same
    codebook, same steps and dt).

    Raises:
        InputError: a missing or unreadable input, or inputs built from different codebooks
            or specs.
    """
    dataset_dir = Path(dataset_dir)
    info = read_info(dataset_dir)
    if codebook_dir is None:
        codebook_dir = dataset_dir / "codebook"
        if not codebook_dir.is_dir():
            raise InputError(dataset_dir, "carries no codebook/ (a dataset made before datasets "
                             "carried their codebook): pass --codebook")
    codebook_dir = Path(codebook_dir)
    info_sha = file_sha256(dataset_dir / "info.json")
    cb = load_codebook(codebook_dir)
    if info["codebook"]["sha256"] != cb.sha256:
        raise InputError(
            codebook_dir,
            f"codebook sha256 {cb.sha256[:12]} differs from the one the dataset was built with "
            f"({info['codebook']['sha256'][:12]}, {dataset_dir / 'info.json'})",
        )
    spec = info["spec"]
    anchors = points_to_frame(np.asarray(cb.anchors, np.float32), info.get("frame", "rep103"))
    if anchors.shape[1] != int(spec["steps"]):
        raise InputError(codebook_dir, f"anchors have {anchors.shape[1]} steps, the dataset "
                         f"{spec['steps']}")
    res, res_path = info.get("residuals"), None  # the scales the dataset carries, if any
    if residuals is not None:  # --residuals overrides them
        res = read_residual_scales(residuals, cb.sha256)
        res_path = Path(res["path"])
    labels = list(info["codebook"].get("labels") or cb.labels)
    return RunInputs(
        dataset_dir=dataset_dir.absolute(),
        info=info,
        info_sha256=info_sha,
        codebook_dir=codebook_dir.absolute(),
        codebook_sha256=cb.sha256,
        anchors=anchors,
        labels=labels,
        dt=float(spec["dt"]),
        residuals_path=res_path.absolute() if res_path else None,
        residuals=res,
    )
