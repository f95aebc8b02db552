"""The paper's clip preprocessing, in its order: [0, 1] -> short side `resize` (bilinear) -> centre crop
-> ImageNet mean/std. No clamping after normalisation (the authors' clamp destroyed negative values)."""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F

MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)
# The frames are laid out C H W before the resize, which runs ~2.5x faster on them than on the channels-last view
# a plain permute of (T, H, W, 3) gives, with the same values to the bit (tested; bench/bench_ingest.py: both)
CHW_RESIZE = True


@dataclass(frozen=True)
class Preprocess:
    resize: int = 256  # shorter side after resizing
    crop: int = 224  # square centre crop
    frames_kept: int = 32  # frames evenly spaced over the clip
    grayscale: bool = False  # one luma channel (the pixel baseline)
    normalize: bool = True  # ImageNet mean/std (off for the pixel baseline: it reconstructs [0, 1] pixels)

    @classmethod
    def from_params(cls, p: dict) -> "Preprocess":
        return cls(p["resize"], p["crop"], p["frames_kept"])

    def describe(self) -> dict:
        return {**asdict(self), "mean": MEAN, "std": STD, "order": "rescale,resize_short_bilinear,center_crop,normalize"}

    def keep(self, n: int) -> np.ndarray:
        return np.linspace(0, n - 1, self.frames_kept).round().astype(int)

    def __call__(self, frames: np.ndarray, offset: tuple[int, int] = (0, 0)) -> torch.Tensor:
        """uint8 (T, H, W, 3) -> float (C, frames_kept, crop, crop). `offset` shifts the crop (training jitter)."""
        if frames.ndim != 4 or frames.shape[-1] != 3:
            raise ValueError(f"expected frames shaped (T, H, W, 3), got {frames.shape}")
        x = torch.from_numpy(np.ascontiguousarray(frames[self.keep(len(frames))]))
        x = x.permute(0, 3, 1, 2)  # T C H W
        if CHW_RESIZE:
            x = x.contiguous()
        x = x.float().div_(255.0)  # in [0, 1]
        if self.grayscale:
            x = (x * torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)).sum(1, keepdim=True)
        h, w = x.shape[-2:]
        scale = self.resize / min(h, w)
        size = (self.resize, max(self.resize, int(w * scale))) if h <= w else (max(self.resize, int(h * scale)), self.resize)
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=False)
        top = int(round((size[0] - self.crop) / 2.0)) + offset[0]  # as torchvision centre_crop
        left = int(round((size[1] - self.crop) / 2.0)) + offset[1]
        top = min(max(top, 0), size[0] - self.crop)
        left = min(max(left, 0), size[1] - self.crop)
        x = x[..., top:top + self.crop, left:left + self.crop]
        if self.normalize and not self.grayscale:
            x = (x - torch.tensor(MEAN).view(1, 3, 1, 1)) / torch.tensor(STD).view(1, 3, 1, 1)
        return x.permute(1, 0, 2, 3).contiguous()  # C T H W
