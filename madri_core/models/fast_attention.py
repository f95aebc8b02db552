"""Window attention of torchvision's SwinTransformer3d through `F.scaled_dot_product_attention`.

torchvision computes each window's attention as explicit matmuls, an added bias, a softmax and another
matmul, rebuilding the shift mask at every call. Here the same arithmetic goes through PyTorch's fused
SDPA kernel, with the relative-position bias and the shift mask combined once per layer and cached.
`use_sdpa(model)` swaps it in per module instance (no global patch); the result matches torchvision's
to float tolerance (tests/test_features.py)."""
from __future__ import annotations

import types

import torch
import torch.nn.functional as F
from torchvision.models.video import swin_transformer as tv


def _window_attention(self, x: torch.Tensor) -> torch.Tensor:
    b, t, h, w, c = x.shape
    window, shift = tv._get_window_and_shift_size(self.shift_size.copy(), [t, h, w], self.window_size.copy())
    pad = tv._compute_pad_size_3d((t, h, w), tuple(window))
    x = F.pad(x, (0, 0, 0, pad[2], 0, pad[1], 0, pad[0]))
    _, tp, hp, wp, _ = x.shape
    shifted = sum(shift) > 0
    if shifted:
        x = torch.roll(x, shifts=(-shift[0], -shift[1], -shift[2]), dims=(1, 2, 3))
    gt, gh, gw = tp // window[0], hp // window[1], wp // window[2]
    n = window[0] * window[1] * window[2]
    x = x.view(b, gt, window[0], gh, window[1], gw, window[2], c)
    x = x.permute(0, 1, 3, 5, 2, 4, 6, 7).reshape(b, gt * gh * gw, n, c)  # B nW N C
    heads = self.num_heads
    qkv = F.linear(x, self.qkv.weight, self.qkv.bias).view(b, gt * gh * gw, n, 3, heads, c // heads)
    q, k, v = qkv.permute(3, 0, 1, 4, 2, 5).unbind(0)  # each B nW heads N d
    mask = _mask(self, q, (tp, hp, wp), window, shift, shifted)
    y = F.scaled_dot_product_attention(q.flatten(0, 1), k.flatten(0, 1), v.flatten(0, 1),
                                       attn_mask=mask.expand(b, -1, -1, -1, -1).flatten(0, 1) if shifted else mask)
    y = y.view(b, gt * gh * gw, heads, n, c // heads).transpose(2, 3).reshape(b, gt * gh * gw, n, c)
    y = F.linear(y, self.proj.weight, self.proj.bias)
    y = y.view(b, gt, gh, gw, window[0], window[1], window[2], c)
    y = y.permute(0, 1, 4, 2, 5, 3, 6, 7).reshape(b, tp, hp, wp, c)
    if shifted:
        y = torch.roll(y, shifts=(shift[0], shift[1], shift[2]), dims=(1, 2, 3))
    return y[:, :t, :h, :w, :].contiguous()


def _mask(self, x, size, window, shift, shifted) -> torch.Tensor:  # x: any tensor of the attention's dtype
    """Relative-position bias (+ the shift mask): (1, heads, N, N), or (1, nW, heads, N, N) when shifted."""
    key = (size, tuple(window), tuple(shift), x.dtype, x.device)
    cache = self.__dict__.setdefault("_sdpa_masks", {})
    if key not in cache:
        bias = self.get_relative_position_bias(list(window)).to(x.dtype)  # 1 heads N N
        if shifted:
            m = tv._compute_attention_mask_3d(x, size, tuple(window), tuple(shift)).to(x.dtype)  # nW N N
            bias = bias.unsqueeze(1) + m.unsqueeze(1).unsqueeze(0)  # 1 nW heads N N
        cache.clear()
        cache[key] = bias
    return cache[key]


def use_sdpa(model: torch.nn.Module) -> torch.nn.Module:
    """Route every window attention of `model` through SDPA (inference: the cached bias is not trained)."""
    for m in model.modules():
        if isinstance(m, tv.ShiftedWindowAttention3d):
            m.forward = types.MethodType(_window_attention, m)
    return model
