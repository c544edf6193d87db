"""The interface every direct learned-action policy implements, its training settings and the registry.

Owns
* `DirectPolicy`: an `nn.Module` that holds its config, the `DataShape` it was built for and its two
  `FeatureNormaliser`s (proprio, action), and implements
    - `window_spec`: which observation history and action targets it trains on (`data.WindowSpec`),
    - `execution`: how the runner turns its predictions into one action per policy period (`ExecutionSpec`),
    - `loss(batch, generator) -> (loss, metrics)` on raw-unit `data.TrainingBatch`es,
    - `predict_chunk(observation, generator) -> (B, n, 6)` raw-unit actions from an `ObservationWindow`;
  inputs are checked by `check_observation` with errors that name the field, its expected shape and dtype;
* `ExecutionSpec`: "receding" (plan, execute `executed_steps` actions from `chunk_offset`, re-plan) or
  "ensemble" (predict every period and average overlapping chunks, ACT's temporal ensembling);
* `TrainSettings`: optimiser, schedule and validation settings, validated in one place;
* `POLICY_NAMES` and `policy_class(name)`: "dp", "act", "octo", "openvla" to their classes (imported lazily).

Each policy module defines its `Config` dataclass and `PRESETS = {"ci" | "cpu" | "gpu": (Config, TrainSettings)}`.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
from typing import ClassVar

import torch
from torch import nn

from proposals.direct.common import FeatureNormaliser
from proposals.direct.data import (ACTION_DIM, DataShape, DemonstrationSet, ObservationWindow, TrainingBatch,
                                   WindowSpec)

POLICY_MODULES = {
    "dp": ("proposals.direct.diffusion_policy", "DiffusionPolicy"),
    "act": ("proposals.direct.act", "ActionChunkingTransformer"),
    "octo": ("proposals.direct.octo", "Octo"),
    "openvla": ("proposals.direct.openvla_tokens", "OpenVLATokens"),
}
POLICY_NAMES = tuple(POLICY_MODULES)
PRESET_NAMES = ("ci", "cpu", "gpu")
LR_SCHEDULES = ("constant", "cosine", "rsqrt")


def policy_class(name: str):
    if name not in POLICY_MODULES:
        raise ValueError(f"unknown policy {name!r}; choose one of {POLICY_NAMES}")
    module, cls = POLICY_MODULES[name]
    return getattr(importlib.import_module(module), cls)


def preset(name: str, preset_name: str):
    """(model Config, TrainSettings) of a policy's named preset."""
    policy_class(name)  # an unknown policy name fails here, naming the choices
    if preset_name not in PRESET_NAMES:
        raise ValueError(f"unknown config {preset_name!r}; choose one of {PRESET_NAMES}")
    return importlib.import_module(POLICY_MODULES[name][0]).PRESETS[preset_name]


@dataclasses.dataclass(frozen=True)
class ExecutionSpec:
    mode: str  # "receding" or "ensemble"
    executed_steps: int = 1  # receding: actions executed per plan
    chunk_offset: int = 0  # receding: index of the chunk's action for the current period
    ensemble_decay: float = 0.01  # ensemble: w_i = exp(-decay * i), i = 0 for the oldest prediction

    def __post_init__(self):
        if self.mode not in ("receding", "ensemble"):
            raise ValueError(f"ExecutionSpec.mode must be 'receding' or 'ensemble', got {self.mode!r}")
        if self.executed_steps < 1 or self.chunk_offset < 0 or not math.isfinite(self.ensemble_decay):
            raise ValueError(f"ExecutionSpec needs executed_steps >= 1, chunk_offset >= 0, finite decay: {self}")


@dataclasses.dataclass(frozen=True)
class TrainSettings:
    """AdamW (torch.optim) with a linear warm-up, then `schedule`: constant, cosine to 0, or inverse square root."""
    steps: int
    batch_size: int
    learning_rate: float
    weight_decay: float
    betas: tuple = (0.9, 0.999)
    schedule: str = "cosine"
    warmup_steps: int = 0
    grad_clip_norm: float | None = 1.0
    ema: bool = False  # evaluate and save the EMA weights (Diffusion Policy)
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    validate_every: int = 200
    validation_windows: int = 256  # anchors of the held-out set used by the periodic validation
    final_validation_windows: int = 2048  # anchors used by the final held-out action error
    seed: int = 0
    device: str = "auto"

    def __post_init__(self):
        object.__setattr__(self, "betas", tuple(self.betas))

        def fail(field, limit, value):
            raise ValueError(f"TrainSettings.{field} must be {limit}, got {value!r}")

        for field in ("steps", "batch_size", "validate_every", "validation_windows", "final_validation_windows"):
            value = getattr(self, field)
            if not (isinstance(value, int) and value >= 1):
                fail(field, "an integer >= 1", value)
        if not (isinstance(self.warmup_steps, int) and 0 <= self.warmup_steps):
            fail("warmup_steps", "an integer >= 0", self.warmup_steps)
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            fail("learning_rate", "a finite number > 0", self.learning_rate)
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            fail("weight_decay", "a finite number >= 0", self.weight_decay)
        if not (len(self.betas) == 2 and all(0 <= b < 1 for b in self.betas)):
            fail("betas", "two numbers in [0, 1)", self.betas)
        if self.schedule not in LR_SCHEDULES:
            fail("schedule", f"one of {LR_SCHEDULES}", self.schedule)
        if self.grad_clip_norm is not None and not (self.grad_clip_norm > 0):
            fail("grad_clip_norm", "None or > 0", self.grad_clip_norm)
        if not (isinstance(self.seed, int) and 0 <= self.seed < 2 ** 63):
            fail("seed", "an integer in [0, 2^63)", self.seed)

    def learning_rate_factor(self, step: int) -> float:
        """Multiplier of `learning_rate` at optimiser step `step` (0-based)."""
        warmup = self.warmup_steps
        if warmup and step < warmup:
            return (step + 1) / warmup
        if self.schedule == "constant":
            return 1.0
        if self.schedule == "rsqrt":
            return math.sqrt(max(warmup, 1) / (step + 1))
        progress = (step - warmup) / max(1, self.steps - warmup)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def _describe(tensor) -> str:
    return f"{tensor.dtype} of shape {tuple(tensor.shape)}" if isinstance(tensor, torch.Tensor) else type(tensor).__name__


class DirectPolicy(nn.Module):
    name: ClassVar[str]
    config_class: ClassVar[type]
    # Parameters of the published model this re-implements, and where the figure comes from.
    original_parameters: ClassVar[float]
    original_description: ClassVar[str]

    def __init__(self, config, data_shape: DataShape, proprio_normalisation: str, action_normalisation: str):
        super().__init__()
        if not isinstance(config, self.config_class):
            raise TypeError(f"{type(self).__name__} needs a {self.config_class.__name__}, got {type(config).__name__}")
        if data_shape.action_dim != ACTION_DIM:
            raise ValueError(f"the direct policies command {ACTION_DIM}-D delta poses, got action_dim "
                             f"{data_shape.action_dim}")
        self.config = config
        self.data_shape = data_shape
        self.proprio_normaliser = FeatureNormaliser(data_shape.proprio_dim, proprio_normalisation)
        self.action_normaliser = FeatureNormaliser(data_shape.action_dim, action_normalisation)

    # ---- what each policy defines
    @property
    def window_spec(self) -> WindowSpec:
        raise NotImplementedError

    @property
    def execution(self) -> ExecutionSpec:
        raise NotImplementedError

    def loss(self, batch: TrainingBatch, generator: torch.Generator) -> tuple[torch.Tensor, dict]:
        raise NotImplementedError

    def predict_chunk(self, observation: ObservationWindow, generator: torch.Generator | None) -> torch.Tensor:
        raise NotImplementedError

    # ---- shared
    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def scale_factor(self) -> float:
        """Our parameter count over the published model's."""
        return self.parameter_count() / self.original_parameters

    def fit_normalisers(self, dataset: DemonstrationSet) -> None:
        self.proprio_normaliser.fit(dataset.proprio)
        self.action_normaliser.fit(dataset.action)

    def check_observation(self, observation: ObservationWindow) -> None:
        """Raise a ValueError naming the first field whose dtype or shape does not fit this policy."""
        if not isinstance(observation, ObservationWindow):
            raise TypeError(f"{self.name}: expected an ObservationWindow, got {type(observation).__name__}")
        shape = self.data_shape
        horizon = self.window_spec.observation_horizon
        batch = observation.proprio.shape[0] if isinstance(observation.proprio, torch.Tensor) else None
        expected = {
            "images": (torch.uint8, (batch, horizon, shape.views, shape.image_height, shape.image_width,
                                     shape.image_channels)),
            "proprio": (torch.float32, (batch, horizon, shape.proprio_dim)),
            "observation_valid": (torch.bool, (batch, horizon)),
            "instruction_embedding": (torch.float32, (batch, shape.embedding_dim)),
            "instruction_tokens": (torch.int64, (batch, shape.instruction_length)),
        }
        for field, (dtype, dims) in expected.items():
            value = getattr(observation, field)
            if not (isinstance(value, torch.Tensor) and value.dtype == dtype and tuple(value.shape) == dims):
                raise ValueError(f"{self.name}: observation.{field} must be {dtype} of shape "
                                 f"{tuple('B' if d is None else d for d in dims)}, got {_describe(value)}")

    def normalised_proprio(self, observation: ObservationWindow) -> torch.Tensor:
        return self.proprio_normaliser.normalise(observation.proprio)

    def config_dict(self) -> dict:
        return dataclasses.asdict(self.config)
