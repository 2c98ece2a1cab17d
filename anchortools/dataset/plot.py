"""Draw a few dataset rows: expert vs target (dreamed) trajectory, the anchor, the agents."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from anchortools.geometry import to_world

__all__ = ["plot_rows"]


def _draw_image(ax: Any, cell: dict[str, Any] | None, missing: bool) -> None:
    from anchortools.images import decode_image

    ax.set_xticks([])
    ax.set_yticks([])
    if cell is None or not cell.get("bytes"):
        ax.set_title("no frame", fontsize=9)
        return
    img = decode_image(cell["bytes"])
    ax.imshow(img)
    ax.set_title(f"camera {img.shape[1]}x{img.shape[0]}" + (" (blank: missing)" if missing
                                                            else ""), fontsize=9)


def plot_rows(
    rows: dict[str, Any], anchors: np.ndarray | None, out: str | Path, max_rows: int = 6
) -> Path:
    """Write a PNG grid of up to ``max_rows`` rows (numpy batch from the reader).

    Each panel (ego frame, x forward up, y left to the left): the expert future (black), the
    row's target trajectory (blue; the dream where it is followed), the dreamed trajectory
    (orange dashes, where the row has one), the nearest anchor (green), agents at t0 as boxes;
    beside it, the row's camera frame where the dataset stores images (``--images``).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    n = min(max_rows, len(rows["kind"]))
    cols = min(3, max(n, 1))
    nrows = max(1, int(np.ceil(n / cols)))
    images = rows.get("image")
    per = 2 if images is not None else 1  # axes per row panel: [image,] trajectories
    fig, axes = plt.subplots(nrows, cols * per, figsize=(4.2 * cols * per, 5.0 * nrows),
                             squeeze=False)
    for i in range(nrows * cols):
        ax = axes[i // cols][(i % cols) * per + per - 1]
        if i >= n:
            for j in range(per):
                axes[i // cols][(i % cols) * per + j].axis("off")
            continue
        if images is not None:
            _draw_image(axes[i // cols][(i % cols) * per], images[i],
                        bool(np.asarray(rows.get("image_missing", [False] * n))[i]))

        def draw(xy: np.ndarray, **kw: Any) -> None:
            xy = np.concatenate([[[0.0, 0.0]], np.asarray(xy, np.float64)])
            ax.plot(-xy[:, 1], xy[:, 0], **kw)  # noqa: B023 (drawn immediately)

        draw(rows["expert_future"][i], color="black", lw=2, label="expert")
        draw(rows["trajectory"][i], color="tab:blue", lw=1.5, label="target")
        dream = rows.get("dream_trajectory")
        if dream is not None and np.isfinite(dream[i]).all():
            draw(dream[i], color="tab:orange", ls="--", lw=1.5, label="dream")
        k = int(rows["anchor_id"][i])
        if anchors is not None:
            draw(anchors[k], color="tab:green", lw=1, label=f"anchor {k}")
        ag, mask = rows["agents"][i], rows["agents_mask"][i]
        for a in ag[mask]:
            x, y, h, _, _, length, width = (float(v) for v in a[:7])
            corners = (
                np.array([[length, width], [length, -width], [-length, -width], [-length, width]])
                * 0.5
            )
            world = np.stack(
                to_world(corners[:, 0], corners[:, 1], x, y, h),
                axis=1,
            )
            ax.add_patch(
                Polygon(
                    np.stack([-world[:, 1], world[:, 0]], 1),
                    closed=True,
                    fill=False,
                    color="tab:red",
                    lw=1,
                )
            )
        ax.add_patch(
            Polygon(
                np.array([[-1.05, 2.45], [1.05, 2.45], [1.05, -2.45], [-1.05, -2.45]]),
                closed=True,
                color="gray",
                alpha=0.4,
            )
        )
        title = f"{rows['kind'][i]}"
        if rows.get("instruction_type") is not None and rows["instruction_type"][i]:
            title += f" / {rows['instruction_type'][i]}"
        if rows.get("safe") is not None and rows["safe"][i] is not None:
            title += " (safe)" if rows["safe"][i] else " (unsafe)"
        ax.set_title(title, fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("-y (m)")
        ax.set_ylabel("x (m)")
        ax.grid(alpha=0.3)
        if i == 0:
            ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
