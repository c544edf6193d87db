"""ACT, Action Chunking with Transformers (Zhao, Kumar, Levine, Finn: "Learning Fine-Grained Bimanual
Manipulation with Low-Cost Hardware", RSS 2023), re-implemented small and from scratch.

Owns `ACTConfig`, `PRESETS`, the DETR-style layers (`DetrEncoderLayer`, `DetrDecoderLayer`) and
`ActionChunkingTransformer`.

As published:
* a conditional VAE over action chunks of k steps. The CVAE encoder (training only) is a transformer
  encoder over [CLS, proprio, a_t ... a_{t+k-1}] with fixed sinusoidal positions and padded actions masked
  out; the CLS output gives the mean and log-variance of a 32-D style variable z (reparameterised);
* the decoder ("policy"): one image trunk shared by the cameras, a 1x1 projection of its feature map to the
  model width, 2-D sine positions on the feature tokens; a transformer encoder over [z, proprio, image
  tokens] (z and proprio with learned positions) and a transformer decoder with k learned queries reading
  that memory; positions are added to queries and keys in every layer, layers are post-norm with ReLU MLPs
  and dropout 0.1 (DETR); a linear head gives the k actions;
* loss = L1 over the chunk (padded steps past the episode end masked) + beta * KL(q(z) || N(0, I)), the KL
  summed over z's dimensions and averaged over the batch, beta = 10 (the paper's KL weight);
* at inference z = 0 (the prior mean); actions and proprio z-scored with training-set statistics;
* execution: a chunk is predicted every policy period and the actions predicted for the current period by
  all chunks that cover it are averaged with weights w_i = exp(-0.01 i), i = 0 for the oldest
  (temporal ensembling; the runner does it, `ExecutionSpec("ensemble", ensemble_decay=0.01)`);
* AdamW, weight decay 1e-4, constant learning rate.

Deviations, and why:
* language: ACT has none and the semantic tasks need it. The instruction embedding (384, frozen MiniLM)
  modulates the backbone's feature map by FiLM (as RT-1's FiLM-conditioned vision) and enters the
  transformer encoder as one more token (linear projection, learned position);
* a learned per-camera embedding is added to the image tokens: the published model concatenates camera
  feature maps along the width with identical positions, leaving cameras to be told apart by content only;
* sizes: ResNet-18 -> a ResNet of one GroupNorm basic block per stage (from scratch, not ImageNet weights
  with frozen BatchNorm); width 512 -> 64-128, MLP 3200 -> 4x width, 4 encoder / 7 decoder layers -> 2-4 / 2-4;
  chunk k = 100 at 50 Hz (2 s) -> k = 10-20 at the 10 Hz policy rate (1-2 s);
* learning rate 1e-5 (published, for days of GPU) -> 1e-3 with warm-up and cosine decay in the CI/CPU
  presets, 3e-4 on GPU: a from-scratch model trained for minutes; the CI preset also drops dropout (0.1
  elsewhere), which only slows a run of a few hundred steps.

Scale: published "around 80M parameters" (ACT paper, Sec. IV); `scale_factor()` = ours / 8.0e7.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from torch import nn

from proposals.direct.base import DirectPolicy, ExecutionSpec, TrainSettings
from proposals.direct.common import (FiLM, ResidualTrunk, images_to_float, sinusoidal_embedding,
                                     sinusoidal_grid_embedding)
from proposals.direct.data import DataShape, ObservationWindow, TrainingBatch, WindowSpec


@dataclasses.dataclass(frozen=True)
class ACTConfig:
    chunk_size: int = 16
    hidden_dim: int = 64
    heads: int = 4
    feedforward_dim: int = 256
    encoder_layers: int = 2
    decoder_layers: int = 2
    cvae_encoder_layers: int = 2
    latent_dim: int = 32
    kl_weight: float = 10.0
    dropout: float = 0.1
    trunk_widths: tuple = (16, 32, 64)
    coordinate_channels: bool = True  # CoordConv channels into the backbone (see the deviations)
    ensemble_decay: float = 0.01
    temporal_ensembling: bool = True  # False: execute each chunk open loop, re-plan every chunk_size periods

    def __post_init__(self):
        object.__setattr__(self, "trunk_widths", tuple(self.trunk_widths))

        def fail(field, limit, value):
            raise ValueError(f"ACTConfig.{field} must be {limit}, got {value!r}")

        for field in ("chunk_size", "hidden_dim", "heads", "feedforward_dim", "encoder_layers", "decoder_layers",
                      "cvae_encoder_layers", "latent_dim"):
            if not (isinstance(getattr(self, field), int) and getattr(self, field) >= 1):
                fail(field, "an integer >= 1", getattr(self, field))
        if self.hidden_dim % self.heads:
            fail("hidden_dim", f"a multiple of heads = {self.heads}", self.hidden_dim)
        if not self.kl_weight >= 0:
            fail("kl_weight", ">= 0", self.kl_weight)
        if not 0 <= self.dropout < 1:
            fail("dropout", "in [0, 1)", self.dropout)


class DetrEncoderLayer(nn.Module):
    """Post-norm self-attention layer; `position` is added to queries and keys (not values)."""

    def __init__(self, dim: int, heads: int, feedforward: int, dropout: float):
        super().__init__()
        self.attention = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.mlp = nn.Sequential(nn.Linear(dim, feedforward), nn.ReLU(), nn.Dropout(dropout),
                                 nn.Linear(feedforward, dim))
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.dropout1, self.dropout2 = nn.Dropout(dropout), nn.Dropout(dropout)

    def forward(self, x, position, ignore_keys=None):
        query = x + position
        x = self.norm1(x + self.dropout1(self.attention(query, query, x, key_padding_mask=ignore_keys,
                                                        need_weights=False)[0]))
        return self.norm2(x + self.dropout2(self.mlp(x)))


class DetrDecoderLayer(nn.Module):
    """Post-norm: self-attention of the queries, cross-attention to the memory, MLP."""

    def __init__(self, dim: int, heads: int, feedforward: int, dropout: float):
        super().__init__()
        self.self_attention = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.cross_attention = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.mlp = nn.Sequential(nn.Linear(dim, feedforward), nn.ReLU(), nn.Dropout(dropout),
                                 nn.Linear(feedforward, dim))
        self.norms = nn.ModuleList([nn.LayerNorm(dim) for _ in range(3)])
        self.dropouts = nn.ModuleList([nn.Dropout(dropout) for _ in range(3)])

    def forward(self, target, query_position, memory, memory_position):
        query = target + query_position
        target = self.norms[0](target + self.dropouts[0](self.self_attention(query, query, target,
                                                                             need_weights=False)[0]))
        attended = self.cross_attention(target + query_position, memory + memory_position, memory,
                                        need_weights=False)[0]
        target = self.norms[1](target + self.dropouts[1](attended))
        return self.norms[2](target + self.dropouts[2](self.mlp(target)))


def kl_to_standard_normal(mean: torch.Tensor, log_variance: torch.Tensor) -> torch.Tensor:
    """KL(N(mean, exp(log_variance)) || N(0, I)) summed over the latent dimensions, averaged over the batch."""
    return (-0.5 * (1.0 + log_variance - mean.pow(2) - log_variance.exp())).sum(-1).mean()


class ActionChunkingTransformer(DirectPolicy):
    name = "act"
    config_class = ACTConfig
    original_parameters = 8.0e7
    original_description = "ACT as published: ResNet-18 backbone, 4+7 transformer layers of width 512 (~80M)"

    def __init__(self, config: ACTConfig, data_shape: DataShape):
        super().__init__(config, data_shape, proprio_normalisation="mean_std", action_normalisation="mean_std")
        d = config.hidden_dim
        layer = lambda: DetrEncoderLayer(d, config.heads, config.feedforward_dim, config.dropout)
        # CVAE encoder: [CLS, proprio, actions] -> z.
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.cvae_proprio = nn.Linear(data_shape.proprio_dim, d)
        self.cvae_actions = nn.Linear(data_shape.action_dim, d)
        self.cvae_layers = nn.ModuleList([layer() for _ in range(config.cvae_encoder_layers)])
        self.register_buffer("cvae_positions", sinusoidal_embedding(
            torch.arange(config.chunk_size + 2), d)[None], persistent=False)
        self.to_latent = nn.Linear(d, 2 * config.latent_dim)
        # Policy: image tokens + [z, proprio, instruction] -> transformer encoder -> k queries -> actions.
        self.trunk = ResidualTrunk(data_shape.image_channels, config.trunk_widths, coordinates=config.coordinate_channels)
        self.film = FiLM(data_shape.embedding_dim, self.trunk.out_channels)
        self.image_projection = nn.Conv2d(self.trunk.out_channels, d, 1)
        grid = (data_shape.image_height // self.trunk.downsampling, data_shape.image_width // self.trunk.downsampling)
        self.register_buffer("image_positions", sinusoidal_grid_embedding(*grid, d), persistent=False)
        self.view_embedding = nn.Parameter(torch.zeros(data_shape.views, 1, d))
        self.latent_projection = nn.Linear(config.latent_dim, d)
        self.proprio_projection = nn.Linear(data_shape.proprio_dim, d)
        self.instruction_projection = nn.Linear(data_shape.embedding_dim, d)
        self.extra_positions = nn.Parameter(torch.zeros(1, 3, d))  # z, proprio, instruction
        self.encoder_layers = nn.ModuleList([layer() for _ in range(config.encoder_layers)])
        self.queries = nn.Parameter(torch.zeros(1, config.chunk_size, d))
        self.decoder_layers = nn.ModuleList([DetrDecoderLayer(d, config.heads, config.feedforward_dim,
                                                              config.dropout) for _ in range(config.decoder_layers)])
        self.decoder_norm = nn.LayerNorm(d)
        self.action_head = nn.Linear(d, data_shape.action_dim)
        for parameter in (self.cls_token, self.view_embedding, self.extra_positions, self.queries):
            nn.init.normal_(parameter, std=0.02)

    @property
    def window_spec(self) -> WindowSpec:
        return WindowSpec(observation_horizon=1, action_offset=0, action_count=self.config.chunk_size)

    @property
    def execution(self) -> ExecutionSpec:
        if self.config.temporal_ensembling:
            return ExecutionSpec("ensemble", ensemble_decay=self.config.ensemble_decay)
        return ExecutionSpec("receding", executed_steps=self.config.chunk_size, chunk_offset=0)

    def encode_style(self, proprio, actions, action_valid):
        """q(z | proprio, chunk): (mean, log_variance), each (B, latent_dim)."""
        tokens = torch.cat([self.cls_token.expand(actions.shape[0], -1, -1), self.cvae_proprio(proprio)[:, None],
                            self.cvae_actions(actions)], dim=1)
        ignore = torch.cat([torch.zeros_like(action_valid[:, :2]), ~action_valid], dim=1)
        for layer in self.cvae_layers:
            tokens = layer(tokens, self.cvae_positions, ignore_keys=ignore)
        return self.to_latent(tokens[:, 0]).chunk(2, dim=-1)

    def decode(self, observation: ObservationWindow, latent: torch.Tensor) -> torch.Tensor:
        """(B, k, 6) normalised actions from the current observation and a style variable."""
        images = images_to_float(observation.images[:, -1])  # (B, V, C, H, W)
        batch, views = images.shape[:2]
        instruction = observation.instruction_embedding.repeat_interleave(views, dim=0)
        features = self.image_projection(self.film(self.trunk(images.flatten(0, 1)), instruction))  # (B*V, d, h, w)
        image_tokens = features.flatten(2).transpose(1, 2).reshape(batch, views, -1, features.shape[1])
        image_positions = (self.image_positions[None] + self.view_embedding).flatten(0, 1)[None]
        proprio = self.normalised_proprio(observation)[:, -1]
        extra = torch.stack([self.latent_projection(latent), self.proprio_projection(proprio),
                             self.instruction_projection(observation.instruction_embedding)], dim=1)
        memory = torch.cat([extra, image_tokens.flatten(1, 2)], dim=1)
        memory_positions = torch.cat([self.extra_positions, image_positions], dim=1)
        for layer in self.encoder_layers:
            memory = layer(memory, memory_positions)
        target = torch.zeros_like(self.queries).expand(batch, -1, -1)
        for layer in self.decoder_layers:
            target = layer(target, self.queries, memory, memory_positions)
        return self.action_head(self.decoder_norm(target))

    def loss(self, batch: TrainingBatch, generator: torch.Generator):
        observation = batch.observation
        self.check_observation(observation)
        actions = self.action_normaliser.normalise(batch.actions)
        mean, log_variance = self.encode_style(self.normalised_proprio(observation)[:, -1], actions,
                                               batch.action_valid)
        noise = torch.randn(mean.shape, generator=generator, device=mean.device)
        latent = mean + (0.5 * log_variance).exp() * noise
        predicted = self.decode(observation, latent)
        valid = batch.action_valid[..., None].to(predicted.dtype)
        l1 = (F.l1_loss(predicted, actions, reduction="none") * valid).mean()
        kl = kl_to_standard_normal(mean, log_variance)
        return l1 + self.config.kl_weight * kl, {"l1": float(l1.detach()), "kl": float(kl.detach())}

    @torch.no_grad()
    def predict_chunk(self, observation: ObservationWindow, generator: torch.Generator | None = None):
        self.check_observation(observation)
        latent = torch.zeros(observation.batch_size, self.config.latent_dim, device=observation.proprio.device)
        return self.action_normaliser.denormalise(self.decode(observation, latent))


PRESETS = {
    "ci": (ACTConfig(chunk_size=10, hidden_dim=64, heads=4, feedforward_dim=128, encoder_layers=2,
                     decoder_layers=1, cvae_encoder_layers=1, trunk_widths=(8, 16, 32), dropout=0.0),
           # 1000 steps at 3e-3: 0.25x the mean predictor's held-out MSE on the synthetic task (600 at 1e-3: 0.59x,
           # 1500 at 1e-3: 0.45x; shared 2-core CPU, one thread, tests/test_direct_policies.py)
           TrainSettings(steps=1000, batch_size=64, learning_rate=3e-3, weight_decay=1e-4, schedule="cosine",
                         warmup_steps=50, grad_clip_norm=1.0, validate_every=100, validation_windows=128,
                         final_validation_windows=512)),
    "cpu": (ACTConfig(chunk_size=16, hidden_dim=96, heads=4, feedforward_dim=384, encoder_layers=3,
                      decoder_layers=3, cvae_encoder_layers=2, trunk_widths=(16, 32, 64)),
            TrainSettings(steps=8000, batch_size=64, learning_rate=1e-3, weight_decay=1e-4, schedule="cosine",
                          warmup_steps=300, grad_clip_norm=1.0, validate_every=500)),
    "gpu": (ACTConfig(chunk_size=20, hidden_dim=256, heads=8, feedforward_dim=1024, encoder_layers=4,
                      decoder_layers=4, cvae_encoder_layers=4, trunk_widths=(32, 64, 128, 256)),
            TrainSettings(steps=8000, batch_size=256, learning_rate=3e-4, weight_decay=1e-4, schedule="cosine",
                          warmup_steps=500, grad_clip_norm=1.0, validate_every=500)),
}
