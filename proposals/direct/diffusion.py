"""The denoising-diffusion arithmetic shared by Diffusion Policy and Octo's diffusion head.

Owns `squared_cosine_betas` (Nichol & Dhariwal 2021's cosine schedule, "squaredcos_cap_v2" in diffusers:
alpha_bar(t) = cos^2(((t/T) + 0.008) / 1.008 * pi/2), beta_i = min(1 - alpha_bar(i+1)/alpha_bar(i), 0.999);
Octo's `cosine_beta_schedule` is the same schedule), `NoiseSchedule` (betas, alphas and their cumulative
product as buffers, forward noising), `ddim_timesteps` and `ddim_step` (Song et al. 2021, eta = 0: a
deterministic map from the initial noise, as Diffusion Policy uses with fewer inference steps), and
`ddpm_step` (Ho et al. 2020's ancestral step with the fixed-large variance beta_t, as Octo samples).

Both models predict the noise epsilon as published (Diffusion Policy's code also offers predicting the clean
sample, `prediction_type="sample"`). Pure tensor functions; nothing here owns a network.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def squared_cosine_betas(steps: int, max_beta: float = 0.999) -> torch.Tensor:
    """float64 (steps,) betas of the squared-cosine schedule."""
    if steps < 1:
        raise ValueError(f"a diffusion schedule needs >= 1 step, got {steps}")

    def alpha_bar(fraction):
        return math.cos((fraction + 0.008) / 1.008 * math.pi / 2) ** 2

    return torch.tensor([min(1.0 - alpha_bar((i + 1) / steps) / alpha_bar(i / steps), max_beta)
                         for i in range(steps)], dtype=torch.float64)


class NoiseSchedule(nn.Module):
    """x_t = sqrt(alpha_bar_t) x_0 + sqrt(1 - alpha_bar_t) eps, t in [0, steps)."""

    def __init__(self, steps: int):
        super().__init__()
        betas = squared_cosine_betas(steps)
        alphas = 1.0 - betas
        self.steps = steps
        # Not saved in checkpoints: rebuilt from the step count, which the config stores.
        self.register_buffer("betas", betas.float(), persistent=False)
        self.register_buffer("alphas", alphas.float(), persistent=False)
        self.register_buffer("alphas_cumprod", torch.cumprod(alphas, 0).float(), persistent=False)

    def add_noise(self, clean: torch.Tensor, noise: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        """`timesteps` (B,) int: one diffusion time per batch row."""
        shape = (-1,) + (1,) * (clean.ndim - 1)
        alpha_bar = self.alphas_cumprod[timesteps].view(shape)
        return alpha_bar.sqrt() * clean + (1.0 - alpha_bar).sqrt() * noise


def ddim_timesteps(train_steps: int, inference_steps: int) -> list[int]:
    """Evenly spaced from the top, "leading" spacing: e.g. 100, 10 -> [90, 80, ..., 0]."""
    if not 1 <= inference_steps <= train_steps:
        raise ValueError(f"DDIM inference steps must be in [1, {train_steps}], got {inference_steps}")
    ratio = train_steps // inference_steps
    return [i * ratio for i in reversed(range(inference_steps))]


def ddim_step(schedule: NoiseSchedule, sample: torch.Tensor, model_output: torch.Tensor, timestep: int,
              previous_timestep: int, clip_sample: float | None = 1.0,
              prediction_type: str = "epsilon") -> torch.Tensor:
    """x_t -> x_{t_prev} with eta = 0: estimate x_0, optionally clip it, re-noise it deterministically.

    `model_output` is the predicted noise (prediction_type "epsilon") or the predicted clean sample
    ("sample"); `previous_timestep` < 0 means the end of the chain (alpha_bar = 1, the clean sample)."""
    alpha_bar = schedule.alphas_cumprod[timestep]
    alpha_bar_previous = (schedule.alphas_cumprod[previous_timestep] if previous_timestep >= 0
                          else torch.ones((), device=sample.device))
    if prediction_type == "epsilon":
        predicted_noise = model_output
        predicted_clean = (sample - (1.0 - alpha_bar).sqrt() * predicted_noise) / alpha_bar.sqrt()
    elif prediction_type == "sample":
        predicted_clean = model_output
        predicted_noise = (sample - alpha_bar.sqrt() * predicted_clean) / (1.0 - alpha_bar).sqrt()
    else:
        raise ValueError(f"prediction_type must be 'epsilon' or 'sample', got {prediction_type!r}")
    if clip_sample is not None:
        predicted_clean = predicted_clean.clamp(-clip_sample, clip_sample)
    return alpha_bar_previous.sqrt() * predicted_clean + (1.0 - alpha_bar_previous).sqrt() * predicted_noise


def ddpm_step(schedule: NoiseSchedule, sample: torch.Tensor, predicted_noise: torch.Tensor, timestep: int,
              noise: torch.Tensor, clip_sample: float | None = None) -> torch.Tensor:
    """x_t -> x_{t-1}: the posterior mean 1/sqrt(alpha_t) (x_t - beta_t / sqrt(1 - alpha_bar_t) eps) plus
    sqrt(beta_t) z for t > 0, then the clip Octo applies to every iterate (its max_action)."""
    alpha = schedule.alphas[timestep]
    beta = schedule.betas[timestep]
    mean = (sample - beta / (1.0 - schedule.alphas_cumprod[timestep]).sqrt() * predicted_noise) / alpha.sqrt()
    result = mean + beta.sqrt() * noise if timestep > 0 else mean
    return result.clamp(-clip_sample, clip_sample) if clip_sample is not None else result
