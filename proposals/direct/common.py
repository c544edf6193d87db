"""Building blocks that several of the direct policies share: images, vision encoders, normalisation, EMA, seeds.

Owns
* `seed_everything`, `resolve_device`, `count_parameters`;
* `images_to_float`: uint8 (..., H, W, 4) camera frames to float (..., 4, H, W) in [-1, 1];
* `FeatureNormaliser`: per-dimension statistics of a training set (mean/std, min/max, 1st/99th percentiles)
  kept as buffers, so they live in the state dict and are saved in the checkpoint with the weights, and the
  three normalisations the policies use: "mean_std" (ACT, Octo), "limits" to [-1, 1] (Diffusion Policy),
  "quantile" 1st/99th percentile to [-1, 1], clipped (OpenVLA);
* `ExponentialMovingAverage`: the warm-up EMA of Diffusion Policy's `EMAModel` (decay 1 - (1 + step)^-0.75,
  capped at 0.9999);
* `with_coordinates`: CoordConv's coordinate channels, an option of both encoders below;
* vision encoders trained from scratch: `ResidualTrunk` (a small ResNet with GroupNorm instead of
  BatchNorm), `SpatialSoftmax` (expected keypoint coordinates), `ConvPatchStem` (the early-convolution stem
  that Octo and ViT-style models use to turn an image into patch tokens);
* `FiLM`: feature-wise modulation x (1 + gamma(c)) + beta(c) (Perez et al. 2018), zero-initialised so that it
  starts as the identity: how language reaches the image features (RT-1's FiLM-EfficientNet, Octo's
  "-film" stems);
* `TransformerBlock`: pre-norm self-attention + MLP with an explicit boolean attention mask (True = may
  attend), LayerNorm/GELU or RMSNorm/SwiGLU; `sinusoidal_embedding`, `sinusoidal_grid_embedding`.

Nothing here knows about a particular policy, the data files or the simulator.
"""

from __future__ import annotations

import copy
import math
import random

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

NORMALISATION_MODES = ("mean_std", "limits", "quantile")


def seed_everything(seed: int) -> None:
    """Seed Python, numpy and torch (all devices): dropout, initialisation and anything without its own generator."""
    random.seed(seed)
    np.random.seed(seed % (1 << 32))
    torch.manual_seed(seed)


def resolve_device(device) -> torch.device:
    """"auto" -> CUDA when available, else CPU; anything else as torch reads it."""
    if device is None or device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def images_to_float(images: torch.Tensor) -> torch.Tensor:
    """uint8 (..., H, W, C) to float32 (..., C, H, W) in [-1, 1]; the depth channel is treated like a colour."""
    if images.dtype != torch.uint8:
        raise ValueError(f"images must be uint8, got {images.dtype}")
    return images.movedim(-1, -3).to(torch.float32).mul_(2.0 / 255.0).sub_(1.0)


def with_coordinates(images: torch.Tensor) -> torch.Tensor:
    """(N, C, H, W) -> (N, C + 2, H, W): x and y pixel-centre coordinates in [-1, 1] appended as channels
    (CoordConv, Liu et al. 2018), so that convolutional features carry where they are, not only what."""
    batch, _, height, width = images.shape
    ys = torch.linspace(-1.0, 1.0, height, device=images.device, dtype=images.dtype)
    xs = torch.linspace(-1.0, 1.0, width, device=images.device, dtype=images.dtype)
    grid = torch.stack([xs[None, :].expand(height, width), ys[:, None].expand(height, width)])
    return torch.cat([images, grid[None].expand(batch, -1, -1, -1)], dim=1)


def group_count(channels: int) -> int:
    """GroupNorm groups: 8 where the channels allow (Diffusion Policy's n_groups), else the largest divisor."""
    return math.gcd(channels, 8)


class FeatureNormaliser(nn.Module):
    """x_normalised = (x - offset) / scale, from training-set statistics held as buffers."""

    def __init__(self, dim: int, mode: str):
        super().__init__()
        if mode not in NORMALISATION_MODES:
            raise ValueError(f"FeatureNormaliser mode must be one of {NORMALISATION_MODES}, got {mode!r}")
        self.mode = mode
        for name in ("offset", "mean", "minimum", "maximum", "q01", "q99"):
            self.register_buffer(name, torch.zeros(dim))
        for name in ("scale", "std"):
            self.register_buffer(name, torch.ones(dim))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    @torch.no_grad()
    def fit(self, values: torch.Tensor) -> "FeatureNormaliser":
        """Statistics of an (N, dim) tensor; dimensions without spread get scale 1 (they only shift)."""
        if values.ndim != 2 or values.shape[1] != self.offset.numel() or values.shape[0] < 1:
            raise ValueError(f"FeatureNormaliser.fit needs (N >= 1, {self.offset.numel()}) values, "
                             f"got {tuple(values.shape)}")
        values = values.to(torch.float64)
        quantiles = torch.quantile(values.cpu(), torch.tensor([0.01, 0.99], dtype=torch.float64), dim=0)
        stats = {"mean": values.mean(0), "std": values.std(0, correction=0), "minimum": values.min(0).values,
                 "maximum": values.max(0).values, "q01": quantiles[0], "q99": quantiles[1]}
        if self.mode == "mean_std":
            offset, half_range = stats["mean"], stats["std"]
        elif self.mode == "limits":
            offset = (stats["maximum"] + stats["minimum"]) / 2
            half_range = (stats["maximum"] - stats["minimum"]) / 2
        else:
            offset = (stats["q99"] + stats["q01"]) / 2
            half_range = (stats["q99"] - stats["q01"]) / 2
        # A constant dimension (zero spread) is centred and left unscaled instead of divided by zero.
        tiny = 1e-8 * torch.clamp(values.abs().max(0).values, min=1.0)
        stats["offset"] = offset
        stats["scale"] = torch.where(half_range > tiny, half_range, torch.ones_like(half_range))
        for name, value in stats.items():
            getattr(self, name).copy_(value.to(torch.float32))
        self.fitted.fill_(True)
        return self

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        y = (x - self.offset) / self.scale
        return y.clamp(-1.0, 1.0) if self.mode == "quantile" else y

    def denormalise(self, y: torch.Tensor) -> torch.Tensor:
        return y * self.scale + self.offset


class ExponentialMovingAverage:
    """A shadow copy of a model whose parameters follow the trained ones with a warm-up decay.

    decay(step) = clamp(1 - (1 + step)^-power, 0, max_decay), step counting optimiser updates from 0 (as
    Diffusion Policy's EMAModel with inv_gamma 1, power 0.75, max 0.9999): early on the average follows the
    weights closely, later it averages over ~1/(1 - decay) updates. Buffers are copied, not averaged.
    """

    def __init__(self, model: nn.Module, power: float = 0.75, max_decay: float = 0.9999):
        if not (0 < power and 0 <= max_decay < 1):
            raise ValueError(f"ExponentialMovingAverage needs power > 0 and 0 <= max_decay < 1, "
                             f"got {power}, {max_decay}")
        self.averaged = copy.deepcopy(model).eval().requires_grad_(False)
        self.power = power
        self.max_decay = max_decay
        self.updates = 0

    def decay(self) -> float:
        if self.updates == 0:
            return 0.0
        return min(self.max_decay, max(0.0, 1.0 - (1.0 + self.updates) ** -self.power))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        decay = self.decay()
        averaged = dict(self.averaged.named_parameters())
        for name, parameter in model.named_parameters():
            averaged[name].lerp_(parameter.detach(), 1.0 - decay)
        averaged_buffers = dict(self.averaged.named_buffers())
        for name, buffer in model.named_buffers():
            averaged_buffers[name].copy_(buffer)
        self.updates += 1


class BasicResidualBlock(nn.Module):
    """ResNet's basic block (two 3x3 convolutions and a shortcut) with GroupNorm."""

    def __init__(self, in_channels: int, out_channels: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride, 1, bias=False)
        self.norm1 = nn.GroupNorm(group_count(out_channels), out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False)
        self.norm2 = nn.GroupNorm(group_count(out_channels), out_channels)
        self.shortcut = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(nn.Conv2d(in_channels, out_channels, 1, stride, bias=False),
                                          nn.GroupNorm(group_count(out_channels), out_channels))

    def forward(self, x):
        y = F.relu(self.norm1(self.conv1(x)))
        return F.relu(self.norm2(self.conv2(y)) + self.shortcut(x))


class ResidualTrunk(nn.Module):
    """A small ResNet: a strided 3x3 stem (ResNet's stem also halves the resolution before the first stage,
    which keeps the full-resolution work to one convolution), then one stage per width, stride 2 from the
    second stage on."""

    def __init__(self, in_channels: int, widths: tuple, blocks_per_stage: int = 1, stem_stride: int = 2,
                 coordinates: bool = False):
        super().__init__()
        self.coordinates = coordinates
        in_channels += 2 if coordinates else 0
        self.stem = nn.Sequential(nn.Conv2d(in_channels, widths[0], 3, stem_stride, 1, bias=False),
                                  nn.GroupNorm(group_count(widths[0]), widths[0]), nn.ReLU())
        blocks, previous = [], widths[0]
        for stage, width in enumerate(widths):
            for index in range(blocks_per_stage):
                blocks.append(BasicResidualBlock(previous, width, 2 if (stage > 0 and index == 0) else 1))
                previous = width
        self.blocks = nn.Sequential(*blocks)
        self.out_channels = previous
        self.downsampling = stem_stride * 2 ** (len(widths) - 1)

    def forward(self, x):
        return self.blocks(self.stem(with_coordinates(x) if self.coordinates else x))


class SpatialSoftmax(nn.Module):
    """Keypoints as expected image coordinates: a 1x1 convolution to K heat maps, a softmax over each map,
    the (x, y) mean of each in [-1, 1]: (B, C, H, W) -> (B, 2K). Position is kept, appearance is pooled."""

    def __init__(self, in_channels: int, keypoints: int):
        super().__init__()
        self.to_heatmaps = nn.Conv2d(in_channels, keypoints, 1)
        self.keypoints = keypoints

    def forward(self, features):
        heatmaps = self.to_heatmaps(features)
        batch, keypoints, height, width = heatmaps.shape
        weights = torch.softmax(heatmaps.flatten(2), dim=-1).view(batch, keypoints, height, width)
        ys = torch.linspace(-1.0, 1.0, height, device=features.device, dtype=weights.dtype)
        xs = torch.linspace(-1.0, 1.0, width, device=features.device, dtype=weights.dtype)
        expected_x = (weights.sum(2) * xs).sum(-1)
        expected_y = (weights.sum(3) * ys).sum(-1)
        return torch.stack([expected_x, expected_y], dim=-1).flatten(1)


class ConvPatchStem(nn.Module):
    """Image to patch tokens by strided 3x3 convolutions (GroupNorm, ReLU) and a 1x1 projection.

    Each width halves the resolution, so a 32x32 image through three widths gives a 4x4 grid of tokens; this
    is the "early convolutions" stem (Xiao et al. 2021) that Octo's SmallStem uses in front of its transformer.
    Returns (B, h*w, token_dim) and the grid size.
    """

    def __init__(self, in_channels: int, widths: tuple, token_dim: int, coordinates: bool = False):
        super().__init__()
        self.coordinates = coordinates
        layers, previous = [], in_channels + (2 if coordinates else 0)
        for width in widths:
            layers += [nn.Conv2d(previous, width, 3, 2, 1), nn.GroupNorm(group_count(width), width), nn.ReLU()]
            previous = width
        self.convolutions = nn.Sequential(*layers)
        self.project = nn.Conv2d(previous, token_dim, 1)
        self.downsampling = 2 ** len(widths)

    def forward(self, x):
        grid = self.project(self.convolutions(with_coordinates(x) if self.coordinates else x))
        return grid.flatten(2).transpose(1, 2), tuple(grid.shape[-2:])


class FiLM(nn.Module):
    """x * (1 + gamma(condition)) + beta(condition), per channel; `channel_dim` 1 for (N, C, ...) maps,
    -1 for (N, L, C) tokens. Starts as the identity (zero-initialised projection)."""

    def __init__(self, condition_dim: int, channels: int):
        super().__init__()
        self.project = nn.Linear(condition_dim, 2 * channels)
        nn.init.zeros_(self.project.weight)
        nn.init.zeros_(self.project.bias)

    def forward(self, x: torch.Tensor, condition: torch.Tensor, channel_dim: int = 1) -> torch.Tensor:
        gamma, beta = self.project(condition).chunk(2, dim=-1)
        shape = [x.shape[0]] + [1] * (x.ndim - 1)
        shape[channel_dim] = -1
        return x * (1.0 + gamma.view(shape)) + beta.view(shape)


def sinusoidal_embedding(positions: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """(N,) -> (N, dim) [sin | cos] features at geometrically spaced frequencies (Vaswani et al. 2017)."""
    half = dim // 2
    frequencies = torch.exp(-math.log(max_period) * torch.arange(half, device=positions.device,
                                                                 dtype=torch.float32) / max(half - 1, 1))
    angles = positions.to(torch.float32)[:, None] * frequencies[None]
    embedding = torch.cat([angles.sin(), angles.cos()], dim=-1)
    return F.pad(embedding, (0, dim - 2 * half))


def sinusoidal_grid_embedding(height: int, width: int, dim: int, device=None) -> torch.Tensor:
    """(height*width, dim) 2-D sine positions (DETR's PositionEmbeddingSine, normalised to 2 pi): half the
    channels encode the row, half the column."""
    rows = torch.arange(height, device=device, dtype=torch.float32).add_(0.5).mul_(2 * math.pi / height)
    cols = torch.arange(width, device=device, dtype=torch.float32).add_(0.5).mul_(2 * math.pi / width)
    row_part = sinusoidal_embedding(rows, dim // 2, max_period=dim)
    col_part = sinusoidal_embedding(cols, dim - dim // 2, max_period=dim)
    return torch.cat([row_part[:, None].expand(height, width, -1), col_part[None].expand(height, width, -1)],
                     dim=-1).reshape(height * width, dim)


class SwiGLU(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.gate_and_value = nn.Linear(dim, 2 * hidden, bias=False)
        self.out = nn.Linear(hidden, dim, bias=False)

    def forward(self, x):
        gate, value = self.gate_and_value(x).chunk(2, dim=-1)
        return self.out(F.silu(gate) * value)


class SelfAttention(nn.Module):
    def __init__(self, dim: int, heads: int, dropout: float = 0.0):
        super().__init__()
        if dim % heads:
            raise ValueError(f"attention width {dim} must be a multiple of the head count {heads}")
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        self.dropout = dropout

    def forward(self, x, attend_mask=None):
        batch, length, dim = x.shape
        q, k, v = self.qkv(x).view(batch, length, 3, self.heads, dim // self.heads).permute(2, 0, 3, 1, 4)
        if attend_mask is not None and attend_mask.ndim == 3:
            attend_mask = attend_mask[:, None]  # (B, L, L) -> one mask for every head
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=attend_mask,
                                           dropout_p=self.dropout if self.training else 0.0)
        return self.out(y.transpose(1, 2).reshape(batch, length, dim))


class TransformerBlock(nn.Module):
    """x + attention(norm(x)), then x + mlp(norm(x)). `attend_mask[i, j]` True lets token i read token j."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0, style: str = "vit"):
        super().__init__()
        if style not in ("vit", "llama"):
            raise ValueError(f"TransformerBlock style must be 'vit' or 'llama', got {style!r}")
        norm = nn.LayerNorm if style == "vit" else nn.RMSNorm
        hidden = int(dim * mlp_ratio)
        self.attention_norm = norm(dim)
        self.attention = SelfAttention(dim, heads, dropout)
        self.mlp_norm = norm(dim)
        self.mlp = (nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim)) if style == "vit"
                    else SwiGLU(dim, hidden))
        self.dropout = nn.Dropout(dropout)

    def forward(self, x, attend_mask=None):
        x = x + self.dropout(self.attention(self.attention_norm(x), attend_mask))
        return x + self.dropout(self.mlp(self.mlp_norm(x)))
