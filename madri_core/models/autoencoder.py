"""The Feature Reconstruction Model: an MLP autoencoder of the multimodal feature vector."""
from __future__ import annotations

import numpy as np
import torch
from torch import nn


def _widths(a: int, b: int, layers: int) -> list[int]:
    """`layers` + 1 widths spaced linearly from a to b (inclusive)."""
    return [int(round(w)) for w in np.linspace(a, b, layers + 1)]


def _block(i: int, o: int, dropout: float) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, o), nn.BatchNorm1d(o), nn.ReLU(inplace=True), nn.Dropout(dropout))


class FeatureAutoencoder(nn.Module):
    """Encoder: `enc_layers` blocks Linear -> BatchNorm1d -> ReLU -> Dropout from `dim` down to
    `bottleneck`; decoder: `dec_layers - 1` such blocks back up, then a plain Linear to `dim`.
    The authors' all-modalities model (1765, 3 + 2 layers, 16): 1765->1182->599->16, 16->890->1765."""

    def __init__(self, dim: int, bottleneck: int = 16, enc_layers: int = 3, dec_layers: int = 2, dropout: float = 0.1):
        super().__init__()
        if dim < 1 or bottleneck < 1 or enc_layers < 1 or dec_layers < 1:
            raise ValueError("dim, bottleneck and the layer counts must be positive")
        enc = _widths(dim, bottleneck, enc_layers)
        dec = _widths(bottleneck, dim, dec_layers)
        self.encoder = nn.Sequential(*[_block(i, o, dropout) for i, o in zip(enc[:-1], enc[1:])])
        self.decoder = nn.Sequential(*[_block(i, o, dropout) for i, o in zip(dec[:-2], dec[1:-1])],
                                     nn.Linear(dec[-2], dec[-1]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # B D -> B D
        return self.decoder(self.encoder(x))
