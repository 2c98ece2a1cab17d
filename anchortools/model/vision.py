"""Image tokens: what reads the batch's camera frames and hands the backbone one token sequence.

The batch carries ``image`` ``(B, F, 3, H, W)`` uint8 RGB (``F = 1 + history_frames``, oldest
first, the current frame last) and ``image_valid`` ``(B, F)`` bool (False for a missing, black
frame). An encoder turns them into ``(B, F * N, D)`` tokens and their mask ``(B, F * N)``: the
``N`` tokens of every frame get the frame's learned embedding, and the tokens of an invalid
frame are zeroed and masked out of attention, so what an invalid frame holds never matters.

- :class:`PatchStem` (``vision="patch"``): three strided convolutions with GELU (an 8 x 8
  patchify, then two 2 x 2 merges: total stride 32, a 7 x 7 grid at 224 x 224), average-pooled
  to at most ``patch_grid`` x ``patch_grid`` tokens per frame (4 x 4 = 16 by default: the
  backbone's sequence, not the stem, is what image tokens make expensive), a linear to the
  backbone's width, learned row and column position embeddings. Trains on a CPU.
- :class:`HFVision` (``vision="hf"``): the vision tower of a local Hugging Face model (SigLIP,
  CLIP, ... anything whose ``AutoModel`` takes ``pixel_values`` and returns
  ``last_hidden_state``; a full SigLIP / CLIP folder gives its vision half) and a linear
  projector to the backbone's width. The frames are resized to the tower's input size and
  normalised with its image processor's mean and std inside the model.

Pixels are normalised inside the model (uint8 in, as the dataset and ``drive`` hand them), and
frames of another size than the config's ``image_size`` are resized first (bilinear).
``transformers`` is imported only by the ``hf`` functions, inside them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from anchortools.errors import InputError, one_line

__all__ = [
    "IMAGE_MEAN",
    "IMAGE_STD",
    "HFVision",
    "PatchStem",
    "VisionEncoder",
    "build_vision",
    "frames_of",
    "load_hf_vision",
    "load_hf_vision_from_run",
    "processor_geometry",
    "save_hf_vision_files",
]

#: ImageNet mean and std of RGB in [0, 1]: the patch stem's pixel normalisation.
IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)


def frames_of(batch: dict, num_frames: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The batch's frames ``(B, F, 3, H, W)`` uint8 and validity ``(B, F)`` bool, the last
    ``num_frames`` of them (a batch with more history frames than the model reads gives its
    newest ones; ``(B, 3, H, W)`` is one frame per row; no ``image_valid``: all valid).

    Raises:
        ValueError: the batch has no ``image``, or fewer frames than the model reads.
    """
    if "image" not in batch:
        raise ValueError("the batch has no 'image': a model with a vision reads camera frames "
                         "(a dataset made with make-dataset --images)")
    img = batch["image"]
    if img.ndim == 4:
        img = img[:, None]
    if img.ndim != 5 or img.shape[2] != 3:
        raise ValueError(f"'image' must be (B, F, 3, H, W), got {tuple(img.shape)}")
    valid = batch.get("image_valid")
    if valid is None:
        valid = torch.ones(img.shape[:2], dtype=torch.bool, device=img.device)
    valid = valid.reshape(img.shape[:2]).bool()
    if img.shape[1] < num_frames:
        raise ValueError(f"the batch has {img.shape[1]} frame(s) per row, the model reads "
                         f"{num_frames} (1 + history_frames)")
    return img[:, -num_frames:], valid[:, -num_frames:]


def _pixels(x: torch.Tensor, size: tuple[int, int], mean: torch.Tensor,
            std: torch.Tensor) -> torch.Tensor:
    """uint8 ``(N, 3, H, W)`` -> normalised float ``(N, 3, h, w)`` at ``size = (w, h)``."""
    x = x.float() / 255.0
    if (x.shape[-1], x.shape[-2]) != tuple(size):
        x = F.interpolate(x, size=(size[1], size[0]), mode="bilinear", align_corners=False,
                          antialias=True)
    return (x - mean.view(1, 3, 1, 1)) / std.view(1, 3, 1, 1)


class VisionEncoder(nn.Module):
    """Frames to tokens: subclasses implement :meth:`encode` (one frame's tokens) and set
    :attr:`tokens_per_frame`; this class adds the per-frame embedding and the masking."""

    tokens_per_frame: int

    def __init__(self, dim: int, num_frames: int) -> None:
        super().__init__()
        self.dim = dim
        self.num_frames = num_frames
        self.frame = nn.Embedding(num_frames, dim)
        nn.init.normal_(self.frame.weight, std=0.02)

    @property
    def num_tokens(self) -> int:
        """Image tokens per row: ``num_frames * tokens_per_frame``."""
        return self.num_frames * self.tokens_per_frame

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """uint8 frames ``(N, 3, H, W)`` -> tokens ``(N, tokens_per_frame, dim)``."""
        raise NotImplementedError

    def forward(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """Image tokens ``(B, F * N, dim)`` (oldest frame first) and their mask
        ``(B, F * N)`` (False for the tokens of an invalid frame, which are zero)."""
        img, valid = frames_of(batch, self.num_frames)
        dev = self.frame.weight.device
        img, valid = img.to(dev), valid.to(dev)
        b, f = img.shape[:2]
        tok = self.encode(img.reshape(b * f, *img.shape[2:]))
        n = tok.shape[1]
        tok = tok.reshape(b, f, n, self.dim) + self.frame.weight[None, :, None]
        tok = torch.where(valid[:, :, None, None], tok, torch.zeros_like(tok))
        mask = valid[:, :, None].expand(b, f, n)
        return tok.reshape(b, f * n, self.dim), mask.reshape(b, f * n)


class PatchStem(VisionEncoder):
    """A convolutional stem (stride 32) with learned 2-D positions, for CPU training.

    The pixel normalisation (``/ 255``, ImageNet mean and std) is folded into the first
    convolution's weights, so the frames are converted to float once and never rescaled.

    Args:
        dim: the backbone's width.
        image_size: ``(width, height)`` of the frames it reads (each side >= 32).
        num_frames: frames per row.
        grid: largest side of the token grid (a larger one is average-pooled to it).
        widths: channels of the three convolutions (8 x 8 / 8, 2 x 2 / 2, 2 x 2 / 2).
    """

    mean: torch.Tensor  # buffers (3,)
    std: torch.Tensor

    def __init__(self, dim: int, image_size: tuple[int, int] | list[int], num_frames: int,
                 grid: int = 4, widths: tuple[int, int, int] = (32, 64, 64)) -> None:
        super().__init__(dim, num_frames)
        w, h = int(image_size[0]), int(image_size[1])
        if min(w, h) < 32:
            raise ValueError(f"vision 'patch' needs frames of at least 32 pixels a side, "
                             f"got {w}x{h}")
        self.image_size = (w, h)
        c1, c2, c3 = widths
        self.patchify = nn.Conv2d(3, c1, 8, stride=8)
        self.convs = nn.Sequential(
            nn.GELU(),
            nn.Conv2d(c1, c2, 2, stride=2), nn.GELU(),
            nn.Conv2d(c2, c3, 2, stride=2), nn.GELU(),
        )
        gh, gw = h // 32, w // 32
        self.grid = (min(gh, grid), min(gw, grid))
        self.pool = (nn.AdaptiveAvgPool2d(self.grid) if (gh, gw) != self.grid
                     else nn.Identity())
        self.proj = nn.Sequential(nn.Linear(c3, dim), nn.LayerNorm(dim))
        self.row = nn.Embedding(self.grid[0], dim)
        self.col = nn.Embedding(self.grid[1], dim)
        nn.init.normal_(self.row.weight, std=0.02)
        nn.init.normal_(self.col.weight, std=0.02)
        self.tokens_per_frame = self.grid[0] * self.grid[1]
        self.register_buffer("mean", torch.tensor(IMAGE_MEAN), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGE_STD), persistent=False)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        x = x.float()  # 0 .. 255
        if (x.shape[-1], x.shape[-2]) != self.image_size:
            w, h = self.image_size
            x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False,
                              antialias=True)
        # conv((x / 255 - mean) / std) as one convolution of x
        wt, bias = self.patchify.weight, self.patchify.bias
        assert bias is not None
        inv = 1.0 / (255.0 * self.std)
        w_x = wt * inv.view(1, 3, 1, 1)
        b_x = bias - (wt * (self.mean / self.std).view(1, 3, 1, 1)).sum(dim=(1, 2, 3))
        g = self.pool(self.convs(F.conv2d(x, w_x, b_x, stride=8)))  # (N, C, gh, gw)
        tok = self.proj(g.flatten(2).transpose(1, 2))  # (N, gh * gw, dim)
        pos = (self.row.weight[:, None] + self.col.weight[None]).reshape(-1, self.dim)
        return tok + pos[None]


def processor_geometry(processor: Any, tower_config: Any) -> dict[str, Any]:
    """The input size ``(width, height)``, mean and std an image processor asks for (its
    centre-crop size where it crops; the tower config's ``image_size`` and 0.5 / 0.5 where it
    says nothing)."""

    def side(d: Any, key: str) -> int | None:
        if d is None:
            return None
        v = d.get(key) if isinstance(d, dict) else getattr(d, key, None)
        return int(v) if v else None

    size: tuple[int, int] | None = None
    crop = getattr(processor, "crop_size", None)
    if getattr(processor, "do_center_crop", False) and side(crop, "height"):
        size = (side(crop, "width") or 0, side(crop, "height") or 0)
    sz = getattr(processor, "size", None)
    if size is None and side(sz, "height") and side(sz, "width"):
        size = (side(sz, "width") or 0, side(sz, "height") or 0)
    if size is None and side(sz, "shortest_edge"):
        e = side(sz, "shortest_edge") or 0
        size = (e, e)
    if size is None:
        e = int(getattr(tower_config, "image_size", 224))
        size = (e, e)
    mean = list(getattr(processor, "image_mean", None) or (0.5, 0.5, 0.5))
    std = list(getattr(processor, "image_std", None) or (0.5, 0.5, 0.5))
    if not getattr(processor, "do_normalize", True):
        mean, std = [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]
    return {"size": size, "mean": [float(v) for v in mean], "std": [float(v) for v in std]}


class HFVision(VisionEncoder):
    """A Hugging Face vision tower and a linear projector to the backbone's width.

    Args:
        tower: the vision model (``tower(pixel_values=...).last_hidden_state``).
        processor: its image processor (input size, mean and std: :func:`processor_geometry`).
        dim: the backbone's width.
        num_frames: frames per row.
    """

    mean: torch.Tensor  # buffers (3,)
    std: torch.Tensor

    def __init__(self, tower: Any, processor: Any, dim: int, num_frames: int) -> None:
        super().__init__(dim, num_frames)
        self.tower = tower
        self.processor = processor
        geo = processor_geometry(processor, tower.config)
        self.image_size = tuple(geo["size"])
        self.register_buffer("mean", torch.tensor(geo["mean"]), persistent=False)
        self.register_buffer("std", torch.tensor(geo["std"]), persistent=False)
        width = int(getattr(tower.config, "hidden_size", 0))
        with torch.no_grad():
            probe = torch.zeros(1, 3, self.image_size[1], self.image_size[0])
            out = self._features(probe)
        self.tokens_per_frame = int(out.shape[1])
        self.proj = nn.Sequential(nn.Linear(width or int(out.shape[-1]), dim), nn.LayerNorm(dim))

    def _features(self, pixels: torch.Tensor) -> torch.Tensor:
        dtype = next(self.tower.parameters()).dtype
        out = self.tower(pixel_values=pixels.to(dtype))
        return out.last_hidden_state.float()

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        pixels = _pixels(x, self.image_size, self.mean, self.std)
        return self.proj(self._features(pixels))


def build_vision(config: Any, dim: int, tower: Any = None,
                 processor: Any = None) -> VisionEncoder | None:
    """The encoder of ``config.vision`` at the backbone's width ``dim`` (None for ``none``);
    ``hf`` takes an already-loaded ``tower`` and ``processor`` or loads them from
    ``config.vision_path``."""
    if config.vision == "none":
        return None
    if config.vision == "patch":
        return PatchStem(dim, config.image_size, config.num_frames, config.patch_grid)
    if tower is None or processor is None:
        tower, processor = load_hf_vision(config.vision_path)
    return HFVision(tower, processor, dim, config.num_frames)


def _vision_half(config: Any, model: Any) -> Any:
    """The vision tower of a loaded model: the model itself, or for a composite (text + vision,
    as a full SigLIP / CLIP folder) its vision model rebuilt as a stand-alone one."""
    from transformers import AutoModel

    vcfg = getattr(config, "vision_config", None)
    if vcfg is None:
        return model
    half = getattr(model, "vision_model", None)
    if half is None:
        raise ValueError(f"{type(model).__name__} has no vision_model")
    tower = AutoModel.from_config(vcfg)
    target = getattr(tower, "vision_model", tower)
    target.load_state_dict(half.state_dict())
    return tower


def load_hf_vision(path: str | Path | None) -> tuple[Any, Any]:
    """The vision tower (pretrained weights) and image processor of a local folder.

    Raises:
        InputError: not a folder, or no loadable vision model / image processor in it.
    """
    from transformers import AutoConfig, AutoImageProcessor, AutoModel

    p = Path(str(path))
    if path is None or not p.is_dir():
        raise InputError(p, "not a folder (a local Hugging Face vision model is needed)")
    try:
        config = AutoConfig.from_pretrained(str(p), local_files_only=True)
        model = AutoModel.from_pretrained(str(p), local_files_only=True)
        tower = _vision_half(config, model)
        processor = AutoImageProcessor.from_pretrained(str(p), local_files_only=True)
    except (OSError, ValueError, KeyError, RuntimeError) as err:
        raise InputError(p, f"cannot load a vision model and its image processor: "
                            f"{one_line(err)}") from None
    if not hasattr(tower.config, "hidden_size"):
        raise InputError(p, f"{type(tower).__name__} is not a vision tower (no hidden_size)")
    return tower, processor


def save_hf_vision_files(folder: str | Path, tower: Any, processor: Any) -> Path:
    """What rebuilds the tower without its source folder: its config and the image processor,
    ``save_pretrained`` into ``folder`` (no weights: the run's checkpoint holds them)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tower.config.save_pretrained(str(folder))
    processor.save_pretrained(str(folder))
    return folder


def load_hf_vision_from_run(folder: str | Path) -> tuple[Any, Any]:
    """The tower built from :func:`save_hf_vision_files`' config (weights random until a
    checkpoint is loaded into it) and the saved image processor.

    Raises:
        InputError: ``folder`` holds no loadable config or image processor.
    """
    from transformers import AutoConfig, AutoImageProcessor, AutoModel

    p = Path(folder)
    try:
        config = AutoConfig.from_pretrained(str(p), local_files_only=True)
        processor = AutoImageProcessor.from_pretrained(str(p), local_files_only=True)
    except (OSError, ValueError, KeyError) as err:
        raise InputError(p, f"cannot load the run's vision files: {one_line(err)}") from None
    return AutoModel.from_config(config), processor
