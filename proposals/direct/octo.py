"""Octo (Octo Model Team: Ghosh, Walke, Pertsch, Black, Mees, et al.: "Octo: An Open-Source Generalist Robot
Policy", RSS 2024), re-implemented small and from scratch (no pre-training on Open X-Embodiment).

Owns `OctoConfig`, `PRESETS`, `TokenLayout` (which token is which, and the block-causal attention rule),
`DiffusionActionHead` and `Octo`.

As published:
* one transformer over [task tokens] + per timestep of a 2-step window [observation tokens, readout token];
  block-causal attention: task tokens see task tokens only; observation tokens of timestep t see the task
  and the observation tokens of timesteps <= t (both cameras at once); the readout of timestep t sees the
  task, observations <= t and readouts <= t (its own group); no task or observation token sees a readout,
  so readouts only read (`TokenLayout.attention_mask`). Observation tokens of padded timesteps (before an
  episode's first step) are hidden from every query;
* observation tokens: each camera through an early-convolution stem (Octo's SmallStem: strided 3x3
  convolutions with GroupNorm, then a patch projection), FiLM-conditioned on the instruction (the stem's
  `use_film` option of the released code, its "small-stem-16-film" encoder; the released checkpoints leave
  it off, here it is on in every preset because from-scratch training has no pre-trained grounding to lean
  on), learned positions per group and timestep; readout tokens are learned positions only;
* pre-LayerNorm ViT blocks (GELU MLP), a final LayerNorm, the readout embedding (mean over the readout
  tokens of a timestep) conditions the action head;
* the diffusion action head: an MLP-ResNet (LayerNorm, Dense 4x, swish, Dense, residual; 3 blocks) over
  [time features (learned Fourier features, MLP), readout embedding, noisy flattened chunk], predicting
  the noise; cosine schedule with 20 steps; every window timestep predicts its own chunk in training (loss
  masked by the timestep and action pad masks), the last one at inference; DDPM ancestral sampling with
  the fixed-large variance and the iterate clipped to +-5 (max_action); actions z-scored;
* action chunk of 4, executed open loop before the next query (`ExecutionSpec("receding", 4)`);
* AdamW, weight decay 0.1, gradient clipping 1.0, linear warm-up then inverse-square-root decay.

Deviations, and why:
* language: Octo's task tokens are a frozen T5-base's per-word outputs. Here the frozen sentence embedding
  (all-MiniLM-L6-v2, 384) is projected to `task_tokens` tokens by one linear map. Chosen over a small
  transformer trained on `instruction_tokens` because it keeps what T5 gives Octo: language understanding
  from a frozen pre-trained encoder, so paraphrases and unseen wordings of an instruction land close
  together, which a text encoder trained from scratch on a few templates cannot learn; per-word granularity
  matters little for one-sentence instructions;
* proprio: one observation token per timestep (linear map of the z-scored wrench, pose, time, stage); the
  published model uses no proprio, this task is force-sensitive and every policy here gets the same sensed
  observation;
* sizes: Octo-Base (width 768, 12 layers, 12 heads; 93M) -> width 64-256, 2-6 layers; head width 256 ->
  128-256; images 256/128 px -> 32/64 px with a 4-8x smaller token grid;
* the CI/CPU presets train minutes with learning rate 1e-3 to 2e-3 (published 3e-4, batch 2048, 300k steps);
* the CI preset's head predicts the clean chunk (`prediction_type="sample"`; the same DDPM sampler, fed the
  noise that the clean estimate implies) and draws 4 diffusion times per example (Octo's
  n_diffusion_samples): with epsilon prediction a sub-minute CPU run leaves the 20-step ancestral sampler
  far from the data (held-out MSE 6x the mean-action predictor's, measured on the synthetic task). The
  cpu preset predicts the clean chunk too (with the noise, 1000 steps on 283 engine demonstrations gave
  9.1x the mean predictor's held-out MSE); the gpu preset predicts the noise, as published.

Scale: Octo-Base has 93M parameters (Octo paper); `scale_factor()` = ours / 9.3e7.
"""

from __future__ import annotations

import dataclasses
import math

import torch
import torch.nn.functional as F
from torch import nn

from proposals.direct.base import DirectPolicy, ExecutionSpec, TrainSettings
from proposals.direct.common import ConvPatchStem, FiLM, TransformerBlock, images_to_float
from proposals.direct.data import DataShape, ObservationWindow, TrainingBatch, WindowSpec
from proposals.direct.diffusion import NoiseSchedule, ddpm_step

TASK, OBSERVATION, READOUT = 0, 1, 2


@dataclasses.dataclass(frozen=True)
class OctoConfig:
    window: int = 2
    action_chunk: int = 4
    executed_actions: int = 4
    token_dim: int = 64
    layers: int = 3
    heads: int = 4
    mlp_ratio: float = 4.0
    dropout: float = 0.0
    stem_widths: tuple = (16, 32, 64)
    coordinate_channels: bool = True  # CoordConv channels into the stems (see the deviations)
    use_film: bool = True  # FiLM the patch tokens by the instruction (Octo's "small-stem-16-film" option)
    task_tokens: int = 4
    readout_tokens: int = 1
    diffusion_steps: int = 20
    diffusion_samples: int = 1  # (time, noise) draws per window timestep and step (Octo's n_diffusion_samples)
    prediction_type: str = "epsilon"  # "sample": the head predicts the clean chunk instead (CI, CPU presets)
    head_hidden_dim: int = 128
    head_blocks: int = 3
    time_dim: int = 32
    max_action: float = 5.0

    def __post_init__(self):
        object.__setattr__(self, "stem_widths", tuple(self.stem_widths))

        def fail(field, limit, value):
            raise ValueError(f"OctoConfig.{field} must be {limit}, got {value!r}")

        for field in ("window", "action_chunk", "token_dim", "layers", "heads", "task_tokens", "readout_tokens",
                      "diffusion_steps", "diffusion_samples", "head_hidden_dim", "head_blocks", "time_dim"):
            if not (isinstance(getattr(self, field), int) and getattr(self, field) >= 1):
                fail(field, "an integer >= 1", getattr(self, field))
        if not 1 <= self.executed_actions <= self.action_chunk:
            fail("executed_actions", f"in [1, action_chunk = {self.action_chunk}]", self.executed_actions)
        if self.token_dim % self.heads:
            fail("token_dim", f"a multiple of heads = {self.heads}", self.token_dim)
        if self.time_dim % 2:
            fail("time_dim", "even (cos and sin halves)", self.time_dim)
        if self.prediction_type not in ("epsilon", "sample"):
            fail("prediction_type", "'epsilon' or 'sample'", self.prediction_type)
        if not self.max_action > 0:
            fail("max_action", "> 0", self.max_action)


@dataclasses.dataclass(frozen=True)
class TokenLayout:
    """The token sequence: kind (TASK/OBSERVATION/READOUT) and timestep (-1 for task tokens) of every token."""
    kinds: tuple
    timesteps: tuple

    @classmethod
    def build(cls, task_tokens: int, observation_tokens_per_step: int, readout_tokens: int, window: int):
        kinds, timesteps = [TASK] * task_tokens, [-1] * task_tokens
        for t in range(window):
            kinds += [OBSERVATION] * observation_tokens_per_step + [READOUT] * readout_tokens
            timesteps += [t] * (observation_tokens_per_step + readout_tokens)
        return cls(tuple(kinds), tuple(timesteps))

    def attention_mask(self, device=None) -> torch.Tensor:
        """(L, L) bool, [query, key] True where the query may attend to the key (Octo's attention rules)."""
        kind = torch.tensor(self.kinds, device=device)
        step = torch.tensor(self.timesteps, device=device)
        query_kind, key_kind = kind[:, None], kind[None, :]
        key_not_later = step[None, :] <= step[:, None]
        sees_task = key_kind == TASK
        sees_observation = (key_kind == OBSERVATION) & (query_kind != TASK) & key_not_later
        sees_readout = (key_kind == READOUT) & (query_kind == READOUT) & key_not_later
        return sees_task | sees_observation | sees_readout


class FourierTimeFeatures(nn.Module):
    """Learned random Fourier features of the diffusion time: [cos(2 pi W t), sin(2 pi W t)]."""

    def __init__(self, dim: int):
        super().__init__()
        self.weights = nn.Parameter(torch.randn(dim // 2, 1) * 0.2)

    def forward(self, time):
        angles = 2 * math.pi * time[:, None].to(self.weights.dtype) @ self.weights.T
        return torch.cat([angles.cos(), angles.sin()], dim=-1)


class MLPResNetBlock(nn.Module):
    def __init__(self, dim: int, dropout: float):
        super().__init__()
        self.net = nn.Sequential(nn.Dropout(dropout), nn.LayerNorm(dim), nn.Linear(dim, 4 * dim), nn.SiLU(),
                                 nn.Linear(4 * dim, dim))

    def forward(self, x):
        return x + self.net(x)


class DiffusionActionHead(nn.Module):
    """eps(noisy chunk, time | readout embedding): Octo's score network (an MLP-ResNet)."""

    def __init__(self, readout_dim: int, chunk_dim: int, hidden_dim: int, blocks: int, time_dim: int,
                 dropout: float = 0.0):
        super().__init__()
        self.time_features = FourierTimeFeatures(time_dim)
        self.time_encoder = nn.Sequential(nn.Linear(time_dim, 2 * time_dim), nn.SiLU(), nn.Linear(2 * time_dim, time_dim))
        self.input = nn.Linear(time_dim + readout_dim + chunk_dim, hidden_dim)
        self.blocks = nn.Sequential(*[MLPResNetBlock(hidden_dim, dropout) for _ in range(blocks)])
        self.output = nn.Linear(hidden_dim, chunk_dim)

    def forward(self, readout, noisy_chunk, time):
        features = torch.cat([self.time_encoder(self.time_features(time)), readout, noisy_chunk], dim=-1)
        return self.output(F.silu(self.blocks(self.input(features))))


class Octo(DirectPolicy):
    name = "octo"
    config_class = OctoConfig
    original_parameters = 9.3e7
    original_description = "Octo-Base (ViT-B width 768, 12 layers; 93M, Octo paper)"

    def __init__(self, config: OctoConfig, data_shape: DataShape):
        super().__init__(config, data_shape, proprio_normalisation="mean_std", action_normalisation="mean_std")
        d = config.token_dim
        self.stems = nn.ModuleList([ConvPatchStem(data_shape.image_channels, config.stem_widths, d,
                                                  coordinates=config.coordinate_channels)
                                    for _ in range(data_shape.views)])
        grid_tokens = ((data_shape.image_height // self.stems[0].downsampling)
                       * (data_shape.image_width // self.stems[0].downsampling))
        self.image_tokens_per_view = grid_tokens
        self.films = nn.ModuleList([FiLM(data_shape.embedding_dim, d) for _ in range(data_shape.views)]
                                   if config.use_film else [])
        observation_tokens = data_shape.views * grid_tokens + 1  # + the proprio token
        self.layout = TokenLayout.build(config.task_tokens, observation_tokens, config.readout_tokens, config.window)
        self.task_projection = nn.Linear(data_shape.embedding_dim, config.task_tokens * d)
        self.task_positions = nn.Parameter(torch.randn(1, config.task_tokens, d) * 0.02)
        self.proprio_projection = nn.Linear(data_shape.proprio_dim, d)
        self.observation_positions = nn.Parameter(torch.randn(1, config.window, observation_tokens, d) * 0.02)
        self.readout_positions = nn.Parameter(torch.randn(1, config.window, config.readout_tokens, d) * 0.02)
        self.blocks = nn.ModuleList([TransformerBlock(d, config.heads, config.mlp_ratio, config.dropout, style="vit")
                                     for _ in range(config.layers)])
        self.final_norm = nn.LayerNorm(d)
        self.chunk_dim = config.action_chunk * data_shape.action_dim
        self.head = DiffusionActionHead(d, self.chunk_dim, config.head_hidden_dim, config.head_blocks,
                                        config.time_dim, config.dropout)
        self.noise_schedule = NoiseSchedule(config.diffusion_steps)
        self.register_buffer("static_attention_mask", self.layout.attention_mask(), persistent=False)
        self.register_buffer("observation_token", torch.tensor(self.layout.kinds) == OBSERVATION, persistent=False)
        self.register_buffer("token_timestep", torch.tensor(self.layout.timesteps).clamp(min=0), persistent=False)

    @property
    def window_spec(self) -> WindowSpec:
        c = self.config
        return WindowSpec(c.window, action_offset=-(c.window - 1), action_count=c.window - 1 + c.action_chunk)

    @property
    def execution(self) -> ExecutionSpec:
        return ExecutionSpec("receding", executed_steps=self.config.executed_actions, chunk_offset=0)

    def readout_embeddings(self, observation: ObservationWindow) -> torch.Tensor:
        """(B, window, token_dim): the transformer's readout embedding of every window timestep."""
        c = self.config
        images = images_to_float(observation.images)  # (B, W, V, C, H, W)
        batch, window = images.shape[:2]
        instruction = observation.instruction_embedding.repeat_interleave(window, dim=0)
        view_tokens = []
        for view, stem in enumerate(self.stems):
            tokens = stem(images[:, :, view].flatten(0, 1))[0]  # (B*W, n, d)
            if c.use_film:
                tokens = self.films[view](tokens, instruction, channel_dim=-1)
            view_tokens.append(tokens.view(batch, window, self.image_tokens_per_view, -1))
        proprio = self.proprio_projection(self.normalised_proprio(observation))[:, :, None]
        observation_tokens = torch.cat(view_tokens + [proprio], dim=2) + self.observation_positions
        readout_tokens = self.readout_positions.expand(batch, -1, -1, -1)
        task = self.task_projection(observation.instruction_embedding).view(batch, c.task_tokens, -1)
        tokens = torch.cat([task + self.task_positions,
                            torch.cat([observation_tokens, readout_tokens], dim=2).flatten(1, 2)], dim=1)
        # Observation tokens of padded timesteps are hidden as keys from every query.
        key_hidden = self.observation_token[None] & ~observation.observation_valid[:, self.token_timestep]
        attend = self.static_attention_mask[None] & ~key_hidden[:, None, :]
        for block in self.blocks:
            tokens = block(tokens, attend)
        tokens = self.final_norm(tokens)
        per_step = tokens[:, c.task_tokens:].view(batch, window, -1, tokens.shape[-1])
        return per_step[:, :, -c.readout_tokens:].mean(dim=2)

    def loss(self, batch: TrainingBatch, generator: torch.Generator):
        observation = batch.observation
        self.check_observation(observation)
        c = self.config
        readouts = self.readout_embeddings(observation)  # (B, W, d)
        actions = self.action_normaliser.normalise(batch.actions).clamp(-c.max_action, c.max_action)
        chunks = actions.unfold(1, c.action_chunk, 1).transpose(-1, -2)  # (B, W, chunk, 6)
        chunk_valid = batch.action_valid.unfold(1, c.action_chunk, 1)  # (B, W, chunk)
        mask = (chunk_valid & observation.observation_valid[..., None])[..., None].expand_as(chunks)
        draws = c.diffusion_samples
        clean = chunks.flatten(2).flatten(0, 1).repeat(draws, 1)  # (draws*B*W, chunk*6)
        noise = torch.randn(clean.shape, generator=generator, device=clean.device)
        time = torch.randint(0, c.diffusion_steps, (clean.shape[0],), generator=generator, device=clean.device)
        predicted = self.head(readouts.flatten(0, 1).repeat(draws, 1), self.noise_schedule.add_noise(clean, noise, time),
                              time)
        weights = mask.flatten(2).flatten(0, 1).repeat(draws, 1).to(predicted.dtype)
        target = noise if c.prediction_type == "epsilon" else clean
        # Octo sums the squared error over action dimensions and averages over the rest.
        loss = ((predicted - target).pow(2) * weights).sum() / weights.sum().clamp(min=1) * self.data_shape.action_dim
        return loss, {f"{c.prediction_type}_mse": float(loss.detach()) / self.data_shape.action_dim}

    @torch.no_grad()
    def sample_normalised(self, readout: torch.Tensor, initial_noise: torch.Tensor,
                          generator: torch.Generator | None) -> torch.Tensor:
        sample = initial_noise
        for step in reversed(range(self.config.diffusion_steps)):
            time = torch.full((sample.shape[0],), step, device=sample.device, dtype=torch.int64)
            noise = (torch.randn(sample.shape, generator=generator, device=sample.device) if step > 0
                     else torch.zeros_like(sample))
            output = self.head(readout, sample, time)
            if self.config.prediction_type == "sample":  # the same step, from the noise the clean estimate implies
                alpha_bar = self.noise_schedule.alphas_cumprod[step]
                output = (sample - alpha_bar.sqrt() * output) / (1.0 - alpha_bar).sqrt()
            sample = ddpm_step(self.noise_schedule, sample, output, step, noise, clip_sample=self.config.max_action)
        return sample

    @torch.no_grad()
    def predict_chunk(self, observation: ObservationWindow, generator: torch.Generator | None):
        self.check_observation(observation)
        readout = self.readout_embeddings(observation)[:, -1]
        noise = torch.randn((readout.shape[0], self.chunk_dim), generator=generator, device=readout.device)
        chunk = self.sample_normalised(readout, noise, generator).view(readout.shape[0], self.config.action_chunk, -1)
        return self.action_normaliser.denormalise(chunk)


PRESETS = {
    "ci": (OctoConfig(token_dim=64, layers=2, heads=4, stem_widths=(8, 16, 32), head_hidden_dim=128,
                      diffusion_samples=4, prediction_type="sample"),
           # 1000 steps: 0.38x the mean predictor's held-out MSE on the synthetic task (600: 0.69x; shared
           # 2-core CPU, one thread, tests/test_direct_policies.py)
           TrainSettings(steps=1000, batch_size=64, learning_rate=2e-3, weight_decay=0.1, schedule="rsqrt",
                         warmup_steps=100, grad_clip_norm=1.0, validate_every=100, validation_windows=128,
                         final_validation_windows=512)),
    "cpu": (OctoConfig(token_dim=96, layers=4, heads=4, stem_widths=(16, 32, 64), head_hidden_dim=192,
                       prediction_type="sample"),
            TrainSettings(steps=8000, batch_size=64, learning_rate=1e-3, weight_decay=0.1, schedule="rsqrt",
                          warmup_steps=500, grad_clip_norm=1.0, validate_every=500)),
    "gpu": (OctoConfig(token_dim=256, layers=6, heads=8, stem_widths=(32, 64, 128, 256), head_hidden_dim=256),
            TrainSettings(steps=8000, batch_size=256, learning_rate=3e-4, weight_decay=0.1, schedule="rsqrt",
                          warmup_steps=1000, grad_clip_norm=1.0, validate_every=500)),
}
