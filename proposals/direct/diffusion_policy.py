"""Diffusion Policy (Chi, Feng, Du, Xu, Cousineau, Burchfiel, Song: "Diffusion Policy: Visuomotor Policy
Learning via Action Diffusion", RSS 2023), the CNN-based variant, re-implemented small and from scratch.

Owns `DiffusionPolicyConfig`, `PRESETS`, `ConditionalUnet1D` and `DiffusionPolicy`.

As published (the "hybrid image" configuration):
* observation horizon To = 2, prediction horizon Tp = 16, Ta = 8 actions executed, then re-plan; the
  predicted sequence starts at the older observation, so the action for the current period is index To - 1
  and the executed ones are [To - 1, To - 1 + Ta) (`ExecutionSpec(chunk_offset=1, executed_steps=8)`);
* the noise-prediction network is a 1-D temporal convolutional U-Net over the action sequence: per level two
  conditional residual blocks (Conv1d-GroupNorm(8)-Mish twice, FiLM in between: a per-channel scale and bias
  computed from the conditioning), stride-2 down/transposed-conv up-sampling, skip connections (the
  full-resolution skip is unused, as in the released network), a sinusoidal diffusion-step embedding through
  an MLP; conditioning = [step embedding, observation features of both steps] (obs_as_global_cond);
* vision: one encoder per camera, a ResNet with GroupNorm in place of BatchNorm (EMA and BatchNorm do not mix)
  ending in spatial-softmax keypoints and a linear layer, trained from scratch, jointly with the U-Net;
  random crop in training and the centre crop at evaluation (crop_fraction, off in the CI preset);
* DDPM training with 100 steps and the squared-cosine schedule, epsilon prediction, MSE; actions
  normalised by their min/max to [-1, 1] (the clipped x_0 range); DDIM with eta = 0 and fewer steps (10) at
  inference; EMA weights (power 0.75, max 0.9999) for evaluation and in the checkpoint;
* AdamW, lr 1e-4, betas (0.95, 0.999), weight decay 1e-6, cosine schedule with 500 warm-up steps (gpu).

Deviations, and why:
* language: the published policy has none, and the semantic tasks cannot be solved without it. The
  instruction embedding (384, frozen MiniLM) modulates each camera's feature map by FiLM before the
  keypoints (so a keypoint can follow "the instructed port", as RT-1's FiLM-conditioned vision does) and,
  through one linear layer, joins the global conditioning;
* sizes: trunk widths, keypoints, U-Net widths (published (512, 1024, 2048), step embedding 128) scaled down to
  what trains on this hardware; ResNet-18 replaced by a ResNet of 1 basic block per stage;
* proprio (wrench, pose, time, stage) is z-scored instead of min/max-scaled (any affine map is equivalent
  for a learned first layer; z-scoring is robust to the wrench's rare spikes);
* the CI/CPU presets train with a larger learning rate and shorter warm-up (minutes of CPU, not days of GPU);
* the CI preset predicts the clean action sequence (`prediction_type="sample"`, the released code's other
  switch) instead of the noise: with epsilon prediction a sub-minute CPU run does not get its samples precise
  enough to beat a mean-action predictor (measured on the synthetic task: held-out MSE 2x the mean
  predictor's after 700 steps, against 0.4-0.5x with sample prediction). The cpu preset does too: trained
  for 500 steps on 283 engine demonstrations with epsilon prediction its held-out MSE was 5.5x the mean
  predictor's (noisy samples); the gpu preset keeps epsilon;
* the loss covers padded actions at episode ends, as the published sampler (edge padding) does.

Scale: published ~ 2.78e8 parameters: the U-Net at (512, 1024, 2048) with 2 x 137-D observation features
(2 cameras x 64 + 9 low-dim) and a 128-D step embedding, built by this module on the meta device (2.556e8),
plus two ResNet-18 trunks (11.2e6 each). `scale_factor()` = our `parameter_count()` / 2.78e8.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from torch import nn

from proposals.direct.base import DirectPolicy, ExecutionSpec, TrainSettings
from proposals.direct.common import FiLM, ResidualTrunk, SpatialSoftmax, images_to_float, sinusoidal_embedding
from proposals.direct.data import DataShape, ObservationWindow, TrainingBatch, WindowSpec
from proposals.direct.diffusion import NoiseSchedule, ddim_step, ddim_timesteps


@dataclasses.dataclass(frozen=True)
class DiffusionPolicyConfig:
    observation_horizon: int = 2
    prediction_horizon: int = 16
    executed_actions: int = 8
    trunk_widths: tuple = (16, 32)
    keypoints: int = 32
    image_feature_dim: int = 64
    language_feature_dim: int = 64
    down_dims: tuple = (64, 128, 256)
    step_embedding_dim: int = 64
    kernel_size: int = 5
    train_diffusion_steps: int = 100
    inference_steps: int = 10
    prediction_type: str = "epsilon"  # or "sample" (x_0), the released code's other switch
    crop_fraction: float = 1.0  # random crop of this fraction of each side in training, centre crop at inference

    def __post_init__(self):
        for name in ("trunk_widths", "down_dims"):
            object.__setattr__(self, name, tuple(getattr(self, name)))

        def fail(field, limit, value):
            raise ValueError(f"DiffusionPolicyConfig.{field} must be {limit}, got {value!r}")

        if self.observation_horizon < 1:
            fail("observation_horizon", ">= 1", self.observation_horizon)
        factor = 2 ** (len(self.down_dims) - 1)
        if self.prediction_horizon % factor:
            fail("prediction_horizon", f"a multiple of {factor} (the U-Net halves it {len(self.down_dims) - 1} "
                 f"times)", self.prediction_horizon)
        if not 1 <= self.executed_actions <= self.prediction_horizon - self.observation_horizon + 1:
            fail("executed_actions", f"in [1, prediction_horizon - observation_horizon + 1 = "
                 f"{self.prediction_horizon - self.observation_horizon + 1}]", self.executed_actions)
        if not 1 <= self.inference_steps <= self.train_diffusion_steps:
            fail("inference_steps", f"in [1, train_diffusion_steps = {self.train_diffusion_steps}]",
                 self.inference_steps)
        if self.prediction_type not in ("epsilon", "sample"):
            fail("prediction_type", "'epsilon' or 'sample'", self.prediction_type)
        if not 0.5 <= self.crop_fraction <= 1.0:
            fail("crop_fraction", "in [0.5, 1]", self.crop_fraction)


class Conv1dBlock(nn.Sequential):
    def __init__(self, in_channels: int, out_channels: int, kernel_size: int):
        super().__init__(nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
                         nn.GroupNorm(8 if out_channels % 8 == 0 else 1, out_channels), nn.Mish())


class ConditionalResidualBlock1D(nn.Module):
    """conv block, FiLM (scale * h + bias from the conditioning), conv block, plus a (1x1) residual."""

    def __init__(self, in_channels: int, out_channels: int, condition_dim: int, kernel_size: int):
        super().__init__()
        self.first = Conv1dBlock(in_channels, out_channels, kernel_size)
        self.second = Conv1dBlock(out_channels, out_channels, kernel_size)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(condition_dim, 2 * out_channels))
        self.residual = nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()

    def forward(self, x, condition):
        scale, bias = self.film(condition).unsqueeze(-1).chunk(2, dim=1)
        return self.second(scale * self.first(x) + bias) + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """eps(x_t, t | global condition) for a (B, T, action_dim) sequence."""

    def __init__(self, action_dim: int, global_condition_dim: int, down_dims: tuple, step_embedding_dim: int,
                 kernel_size: int):
        super().__init__()
        self.step_embedding_dim = step_embedding_dim
        self.step_encoder = nn.Sequential(nn.Linear(step_embedding_dim, 4 * step_embedding_dim), nn.Mish(),
                                          nn.Linear(4 * step_embedding_dim, step_embedding_dim))
        condition_dim = step_embedding_dim + global_condition_dim
        widths = (action_dim,) + tuple(down_dims)
        levels = list(zip(widths[:-1], widths[1:]))
        block = lambda i, o: ConditionalResidualBlock1D(i, o, condition_dim, kernel_size)
        self.down = nn.ModuleList()
        for index, (in_width, out_width) in enumerate(levels):
            last = index == len(levels) - 1
            self.down.append(nn.ModuleList([block(in_width, out_width), block(out_width, out_width),
                                            nn.Identity() if last else nn.Conv1d(out_width, out_width, 3, 2, 1)]))
        self.middle = nn.ModuleList([block(widths[-1], widths[-1]), block(widths[-1], widths[-1])])
        self.up = nn.ModuleList()
        for in_width, out_width in reversed(levels[1:]):
            self.up.append(nn.ModuleList([block(2 * out_width, in_width), block(in_width, in_width),
                                          nn.ConvTranspose1d(in_width, in_width, 4, 2, 1)]))
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel_size),
                                   nn.Conv1d(down_dims[0], action_dim, 1))

    def forward(self, sample, timesteps, global_condition):
        step = self.step_encoder(sinusoidal_embedding(timesteps, self.step_embedding_dim))
        condition = torch.cat([step, global_condition], dim=-1)
        x = sample.transpose(1, 2)
        skips = []
        for first, second, downsample in self.down:
            x = second(first(x, condition), condition)
            skips.append(x)
            x = downsample(x)
        for block in self.middle:
            x = block(x, condition)
        # The deepest skips pair with the up levels; the full-resolution one is left unused (as published).
        for (first, second, upsample), skip in zip(self.up, reversed(skips[1:])):
            x = upsample(second(first(torch.cat([x, skip], dim=1), condition), condition))
        return self.final(x).transpose(1, 2)


class KeypointImageEncoder(nn.Module):
    """One camera: ResNet trunk -> FiLM by the instruction -> spatial-softmax keypoints -> linear features."""

    def __init__(self, widths: tuple, keypoints: int, feature_dim: int, in_channels: int, instruction_dim: int):
        super().__init__()
        self.trunk = ResidualTrunk(in_channels, widths)
        self.film = FiLM(instruction_dim, self.trunk.out_channels)
        self.keypoints = SpatialSoftmax(self.trunk.out_channels, keypoints)
        self.project = nn.Linear(2 * keypoints, feature_dim)

    def forward(self, images, instruction):
        return self.project(self.keypoints(self.film(self.trunk(images), instruction)))


class DiffusionPolicy(DirectPolicy):
    name = "dp"
    config_class = DiffusionPolicyConfig
    original_parameters = 2.78e8
    original_description = ("Diffusion Policy CNN, hybrid image config: U-Net (512, 1024, 2048) + 2 ResNet-18 "
                            "(counted by this module at those sizes on the meta device, plus 2 x 11.2M)")

    def __init__(self, config: DiffusionPolicyConfig, data_shape: DataShape):
        super().__init__(config, data_shape, proprio_normalisation="mean_std", action_normalisation="limits")
        self.crop_size = (round(data_shape.image_height * config.crop_fraction),
                          round(data_shape.image_width * config.crop_fraction))
        self.image_encoders = nn.ModuleList([
            KeypointImageEncoder(config.trunk_widths, config.keypoints, config.image_feature_dim,
                                 data_shape.image_channels, data_shape.embedding_dim)
            for _ in range(data_shape.views)])
        self.language = nn.Linear(data_shape.embedding_dim, config.language_feature_dim)
        per_step = data_shape.views * config.image_feature_dim + data_shape.proprio_dim
        condition_dim = config.observation_horizon * per_step + config.language_feature_dim
        self.unet = ConditionalUnet1D(data_shape.action_dim, condition_dim, config.down_dims,
                                      config.step_embedding_dim, config.kernel_size)
        self.noise_schedule = NoiseSchedule(config.train_diffusion_steps)

    @property
    def window_spec(self) -> WindowSpec:
        c = self.config
        return WindowSpec(c.observation_horizon, action_offset=-(c.observation_horizon - 1),
                          action_count=c.prediction_horizon)

    @property
    def execution(self) -> ExecutionSpec:
        return ExecutionSpec("receding", executed_steps=self.config.executed_actions,
                             chunk_offset=self.config.observation_horizon - 1)

    def _crop(self, images: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        """(N, C, H, W): a random crop per image in training (generator given), else the centre crop."""
        height, width = images.shape[-2:]
        crop_h, crop_w = self.crop_size
        if (crop_h, crop_w) == (height, width):
            return images
        if generator is None:
            top, left = (height - crop_h) // 2, (width - crop_w) // 2
            return images[..., top:top + crop_h, left:left + crop_w]
        count = images.shape[0]
        tops = torch.randint(0, height - crop_h + 1, (count,), generator=generator, device=images.device)
        lefts = torch.randint(0, width - crop_w + 1, (count,), generator=generator, device=images.device)
        rows = (tops[:, None] + torch.arange(crop_h, device=images.device))[:, None, :, None]
        cols = (lefts[:, None] + torch.arange(crop_w, device=images.device))[:, None, None, :]
        index = torch.arange(count, device=images.device)[:, None, None, None]
        channels = torch.arange(images.shape[1], device=images.device)[None, :, None, None]
        return images[index, channels, rows, cols]

    def observation_features(self, observation: ObservationWindow, crop_generator=None) -> torch.Tensor:
        """(B, condition_dim): per step [camera features..., proprio], both steps, then the language feature."""
        images = images_to_float(observation.images)  # (B, To, V, C, H, W)
        batch, horizon = images.shape[:2]
        instruction = observation.instruction_embedding.repeat_interleave(horizon, dim=0)
        per_view = []
        for view, encoder in enumerate(self.image_encoders):
            frames = self._crop(images[:, :, view].flatten(0, 1), crop_generator)
            per_view.append(encoder(frames, instruction).view(batch, horizon, -1))
        per_step = torch.cat(per_view + [self.normalised_proprio(observation)], dim=-1)
        return torch.cat([per_step.flatten(1), self.language(observation.instruction_embedding)], dim=-1)

    def loss(self, batch: TrainingBatch, generator: torch.Generator):
        self.check_observation(batch.observation)
        condition = self.observation_features(batch.observation, crop_generator=generator)
        clean = self.action_normaliser.normalise(batch.actions)
        noise = torch.randn(clean.shape, generator=generator, device=clean.device)
        timesteps = torch.randint(0, self.noise_schedule.steps, (clean.shape[0],), generator=generator,
                                  device=clean.device)
        predicted = self.unet(self.noise_schedule.add_noise(clean, noise, timesteps), timesteps, condition)
        loss = F.mse_loss(predicted, noise if self.config.prediction_type == "epsilon" else clean)
        return loss, {f"{self.config.prediction_type}_mse": float(loss.detach())}

    @torch.no_grad()
    def sample_normalised(self, condition: torch.Tensor, initial_noise: torch.Tensor) -> torch.Tensor:
        """DDIM (eta = 0) from `initial_noise`: a deterministic function of the noise and the condition."""
        sample = initial_noise
        timesteps = ddim_timesteps(self.noise_schedule.steps, self.config.inference_steps)
        for index, timestep in enumerate(timesteps):
            previous = timesteps[index + 1] if index + 1 < len(timesteps) else -1
            step = torch.full((sample.shape[0],), timestep, device=sample.device, dtype=torch.int64)
            sample = ddim_step(self.noise_schedule, sample, self.unet(sample, step, condition), timestep, previous,
                               prediction_type=self.config.prediction_type)
        return sample

    @torch.no_grad()
    def predict_chunk(self, observation: ObservationWindow, generator: torch.Generator | None):
        self.check_observation(observation)
        condition = self.observation_features(observation)
        noise = torch.randn((observation.batch_size, self.config.prediction_horizon, self.data_shape.action_dim),
                            generator=generator, device=condition.device)
        return self.action_normaliser.denormalise(self.sample_normalised(condition, noise))


_DP_GPU = TrainSettings(steps=6000, batch_size=256, learning_rate=1e-4, weight_decay=1e-6, betas=(0.95, 0.999),
                        schedule="cosine", warmup_steps=500, grad_clip_norm=None, ema=True, validate_every=500)
PRESETS = {
    "ci": (DiffusionPolicyConfig(trunk_widths=(16, 32), keypoints=16, image_feature_dim=32,
                                 language_feature_dim=32, down_dims=(32, 64, 128), step_embedding_dim=32,
                                 prediction_type="sample"),
           TrainSettings(steps=700, batch_size=64, learning_rate=2e-3, weight_decay=1e-6, betas=(0.95, 0.999),
                         schedule="cosine", warmup_steps=50, grad_clip_norm=1.0, ema=True, ema_power=0.75,
                         validate_every=100, validation_windows=128, final_validation_windows=512)),
    "cpu": (DiffusionPolicyConfig(trunk_widths=(24, 48), keypoints=32, image_feature_dim=48,
                                  language_feature_dim=48, down_dims=(40, 80, 160), step_embedding_dim=48,
                                  crop_fraction=0.9, prediction_type="sample"),
            TrainSettings(steps=8000, batch_size=64, learning_rate=1e-3, weight_decay=1e-6, betas=(0.95, 0.999),
                          schedule="cosine", warmup_steps=200, grad_clip_norm=1.0, ema=True, validate_every=500)),
    "gpu": (DiffusionPolicyConfig(trunk_widths=(32, 64, 128), keypoints=32, image_feature_dim=64,
                                  language_feature_dim=64, down_dims=(128, 256, 512), step_embedding_dim=128,
                                  crop_fraction=0.9),
            _DP_GPU),
}
