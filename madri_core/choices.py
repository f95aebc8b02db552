"""The enumerations parameters choose from, each defined once here and imported by the module that implements it
(`features`: the inference modes; `models/swin`: the backbones and their stems), so that `params.validate` checks a
parameter set without importing torch."""
from __future__ import annotations

MODES = ("fp32", "bf16", "sdpa", "bf16+sdpa", "compile", "bf16+compile", "openvino")  # features.extract
# torchvision's video Swin backbones, by the name of their weights enum; `custom`: one built from the params'
# patch_size, embed_dim, depths, heads and window (no weights)
ARCHS = {"swin3d_t": "Swin3D_T_Weights", "swin3d_s": "Swin3D_S_Weights", "swin3d_b": "Swin3D_B_Weights"}
CUSTOM = "custom"
STEMS = ("patch", "conv", "motion")  # the custom backbone's patch embedding (models/swin.STEMS builds each)
