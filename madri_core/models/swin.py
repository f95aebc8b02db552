"""torchvision's SwinTransformer3d as the action-recognition backbone (head -> the 7 HRI actions).

Pure module file: building, weight loading and the feature view. Nothing is ever downloaded: Kinetics
weights come from a file the user gives, or from torchvision's cache under $TORCH_HOME."""
from __future__ import annotations

from functools import partial
from pathlib import Path

import torch
from torch import nn

from ..choices import ARCHS, CUSTOM, STEMS as STEM_NAMES


def _builder(arch: str):
    """(torchvision's builder, its weights enum). torchvision is imported here, not with this module: it pulls in
    torch._dynamo (seconds), which a process that only reads cached features never needs."""
    from torchvision.models import video
    return getattr(video, arch), getattr(video, ARCHS[arch])


class WeightsError(ValueError):
    pass


class ConvStem(nn.Module):
    """Patch embedding through two 3x3x3 convolutions (stride 1x2x2 each), then a strided projection to
    the patch grid. Same contract as torchvision's PatchEmbed3d: B C T H W -> B T' H' W' C. A small Swin
    trained from scratch learns with it where a single patchify layer does not (measured). GroupNorm, not BatchNorm: per-sample statistics keep DDP shards equal to one big batch.

    `motion`: the convolutions also see each frame's difference from the one before (zero for the
    first), signed: what moved, and which way, with the static scene (clothes, furniture) cancelled.
    The input stays B 3 T H W; the difference is computed inside, so extraction needs nothing else.

    `input_size` (T, H, W): adds a learned absolute position embedding over the patch grid of that input
    (Swin has only relative position biases). With a fixed camera, where a token sits (over the box, at
    the handover point) and when (early or late in the clip) is information: the cup in the gripper
    above the box early in a clip is a placing, late in it a picking up."""

    def __init__(self, patch_size, in_channels: int = 3, embed_dim: int = 96, norm_layer=None, motion: bool = False,
                 input_size: tuple[int, int, int] | None = None):
        super().__init__()
        self.motion = motion
        in_channels = 2 * in_channels if motion else in_channels
        pt, ph, pw = patch_size
        if ph % 4 or pw % 4:
            raise ValueError(f"the conv stem needs spatial patch sizes divisible by 4, got {patch_size}")
        mid = max(embed_dim // 2, 16)
        self.body = nn.Sequential(
            nn.Conv3d(in_channels, mid, 3, stride=(1, 2, 2), padding=1, bias=False), nn.GroupNorm(4, mid), nn.GELU(),
            nn.Conv3d(mid, mid, 3, stride=(1, 2, 2), padding=1, bias=False), nn.GroupNorm(4, mid), nn.GELU(),
            nn.Conv3d(mid, embed_dim, (pt, ph // 4, pw // 4), stride=(pt, ph // 4, pw // 4)))
        self.norm = norm_layer(embed_dim) if norm_layer is not None else nn.Identity()
        self.input_size = tuple(input_size) if input_size else None
        if self.input_size:
            with torch.no_grad():
                grid = self.body(torch.zeros(1, in_channels, *self.input_size)).shape[2:]
            self.pos_embed = nn.Parameter(torch.zeros(1, *grid, embed_dim))
            nn.init.trunc_normal_(self.pos_embed, std=0.02)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.input_size and tuple(x.shape[2:]) != self.input_size:
            raise ValueError(f"this backbone's position embedding is for clips of {self.input_size} (frames, height, "
                             f"width); got {tuple(x.shape[2:])}: preprocess with the checkpoint's frames_kept and crop")
        if self.motion:
            x = torch.cat([x, torch.cat([torch.zeros_like(x[:, :, :1]), x.diff(dim=2)], 2)], 1)
        x = self.norm(self.body(x).permute(0, 2, 3, 4, 1))  # B T' H' W' C
        return x + self.pos_embed if self.input_size else x


STEMS = {"patch": None, "conv": ConvStem, "motion": partial(ConvStem, motion=True)}  # None: torchvision's PatchEmbed3d
assert tuple(STEMS) == STEM_NAMES, "choices.STEMS names the stems built here"


def weights_filename(arch: str) -> str:
    """The file name torchvision caches Kinetics-400 weights under (the user places it there)."""
    return _builder(arch)[1].KINETICS400_V1.url.rsplit("/", 1)[-1]


def find_weights(arch: str, weights: str = "") -> Path | None:
    """The weights file: the one given (it must exist), else torchvision's cache, else None."""
    if weights:
        p = Path(weights).expanduser()
        if not p.is_file():
            raise WeightsError(f"{p}: weights file not found (set `weights` to a Kinetics-400 state dict of {arch}, "
                               "or leave it empty to start from random initialisation)")
        return p
    if arch in ARCHS:
        p = Path(torch.hub.get_dir()) / "checkpoints" / weights_filename(arch)
        if p.is_file():
            return p
    return None


def load_state_dict(model: nn.Module, path: Path) -> None:
    """Load a state dict into `model`, strictly; a corrupt or mismatched file is a clear error."""
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise WeightsError(f"{path}: not a readable PyTorch state dict ({type(e).__name__}: {e})") from e
    if isinstance(sd, dict) and "model" in sd and isinstance(sd["model"], dict):
        sd = sd["model"]
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise WeightsError(f"{path}: holds no state dict of tensors")
    own = model.state_dict()
    missing = [k for k in own if k not in sd]
    unexpected = [k for k in sd if k not in own]
    shapes = [f"{k}: file {tuple(sd[k].shape)} vs model {tuple(own[k].shape)}" for k in own
              if k in sd and sd[k].shape != own[k].shape]
    if missing or unexpected or shapes:
        raise WeightsError(f"{path}: does not match {type(model).__name__} — {len(missing)} missing keys "
                           f"{missing[:3]}, {len(unexpected)} unexpected {unexpected[:3]}, {len(shapes)} shape "
                           f"mismatches {shapes[:2]}")
    model.load_state_dict(sd)


def build_backbone(cfg: dict, num_classes: int) -> tuple[SwinTransformer3d, str]:
    """(model with a `num_classes` head, where its weights came from)."""
    arch, bins = cfg["backbone"], cfg.get("time_bins", 1)
    if arch == CUSTOM:
        patch_embed = STEMS[cfg["stem"]]
        if cfg.get("pos_embed"):
            patch_embed = partial(patch_embed, input_size=(cfg["frames_kept"], cfg["crop"], cfg["crop"]))
        from torchvision.models.video import SwinTransformer3d
        model = SwinTransformer3d(patch_size=list(cfg["patch_size"]), embed_dim=cfg["embed_dim"],
                                  depths=list(cfg["depths"]), num_heads=list(cfg["num_heads"]),
                                  window_size=list(cfg["window_size"]), stochastic_depth_prob=cfg.get("ft_drop_path", 0.1),
                                  num_classes=num_classes, patch_embed=patch_embed)
        model = with_time_bins(model, bins)  # before loading: a custom file holds the binned head
        if cfg.get("weights"):
            load_state_dict(model, find_weights(arch, cfg["weights"]))
            return model, f"file {cfg['weights']}"
        return model, "random initialisation (custom configuration, no weights)"
    builder = _builder(arch)[0]
    path = find_weights(arch, cfg.get("weights", ""))
    model = builder(weights=None, num_classes=400)
    if path is None:
        source = "random initialisation (no Kinetics-400 weights file given or cached)"
    else:
        load_state_dict(model, path)
        source = f"Kinetics-400 weights from {path}"
    model.head = nn.Linear(model.head.in_features, num_classes)
    return with_time_bins(model, bins), source


def with_time_bins(model: SwinTransformer3d, bins: int) -> SwinTransformer3d:
    """The classifier head sees the last stage pooled over space and over `bins` consecutive stretches
    of time instead of over everything: what happened in the first part of the clip apart from what
    happened later. Placing a cup and picking it up show the same arm, cup and box in opposite orders;
    a global average cannot tell them apart unless the blocks have encoded the order into every token.
    One bin is torchvision's global pooling. The feature vector (`features`) stays the global average,
    num_features long, whatever the bins: the mean of equal bins."""
    if bins == 1:
        return model
    model.avgpool = nn.AdaptiveAvgPool3d((bins, 1, 1))
    model.head = nn.Linear(model.head.in_features * bins, model.head.out_features)
    return model


def feature_dim(model: SwinTransformer3d) -> int:
    return model.num_features


def features(model: SwinTransformer3d, x: torch.Tensor) -> torch.Tensor:
    """B C T H W -> B num_features: the last stage, normalised and averaged over time and space (the
    vector torchvision's classifier sees; with `time_bins` the head sees the bins, the features their mean:
    for detection the paper's num_features-long vector, measured better on validation videos for the
    multimodal models than the bins laid side by side)."""
    x = model.patch_embed(x)  # B T H W C
    x = model.features(model.pos_drop(x))
    return model.norm(x).mean(dim=(1, 2, 3))


def features_and_logits(model: SwinTransformer3d, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One pass for both: the feature vector (`features`) and the classifier's logits (torchvision's forward)."""
    x = model.patch_embed(x)
    x = model.norm(model.features(model.pos_drop(x)))  # B T H W C
    feats = x.mean(dim=(1, 2, 3))
    pooled = torch.flatten(model.avgpool(x.permute(0, 4, 1, 2, 3)), 1)
    return feats, model.head(pooled)
