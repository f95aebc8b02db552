"""The full-video baseline: a 3D-convolutional autoencoder over raw (grayscale) pixel clips."""
from __future__ import annotations

import torch
from torch import nn


class PixelAutoencoder(nn.Module):
    """B C T H W -> B C T H W. Each encoder stage is Conv3d(3, stride 2) -> BatchNorm3d -> ReLU, halving
    H and W (and T from the second stage on); the decoder mirrors it with transposed convolutions and
    ends in a plain conv + sigmoid (pixels lie in [0, 1]). T, H and W must be divisible by the total
    stride (H, W: 2^stages; T: 2^(stages-1))."""

    def __init__(self, in_channels: int = 1, channels=(16, 32, 64)):
        super().__init__()
        self.stages = len(channels)
        enc, c = [], in_channels
        for i, w in enumerate(channels):
            st = (1 if i == 0 else 2, 2, 2)
            enc += [nn.Conv3d(c, w, 3, stride=st, padding=1), nn.BatchNorm3d(w), nn.ReLU(inplace=True)]
            c = w
        self.encoder = nn.Sequential(*enc)
        dec = []
        for i in reversed(range(len(channels))):
            o = channels[i - 1] if i > 0 else channels[0]
            st = (1 if i == 0 else 2, 2, 2)
            dec += [nn.ConvTranspose3d(c, o, 3, stride=st, padding=1, output_padding=(st[0] - 1, 1, 1)),
                    nn.BatchNorm3d(o), nn.ReLU(inplace=True)]
            c = o
        dec += [nn.Conv3d(c, in_channels, 3, padding=1), nn.Sigmoid()]
        self.decoder = nn.Sequential(*dec)

    def check(self, shape) -> None:
        t, h, w = shape[-3:]
        s = 2 ** self.stages
        if h % s or w % s or t % (s // 2):
            raise ValueError(f"clip of {t}x{h}x{w}: T must be divisible by {s // 2} and H, W by {s} "
                             f"for {self.stages} stages")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.check(x.shape)
        return self.decoder(self.encoder(x))
