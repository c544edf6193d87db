"""The proposal model's configuration: sizes, input scales, loss weights and the training recipe, per preset.

Owns `VLAConfig` (what the network is: image resolutions, widths, depths, the glimpse, the input scales;
static, hashable, JSON round-trip), `LossWeights`, `TrainSettings` and the presets `tiny`, `cpu`, `gpu`
(`preset(name) -> (VLAConfig, TrainSettings)`), and the output sizes every backend shares (`NUM_SLOTS`,
`NUM_STAGES`, `NUM_REGIMES`, `VOCABULARY_SIZE`, `TOKEN_LENGTH`, `EMBEDDING_DIM`). It imports neither torch nor
JAX: the torch model (`model.py`), its JAX port (`jax_model.py`), the data contract (`data.py`) and the
source (`source.py`) all read it.

Why these sizes (the presets):

* `tiny` is the CI model: 32 x 32 views, 16/32-channel convolutions (the first with stride 2), 48-wide
  tokens, one language layer and two fusion layers (0.13 M parameters). It learns the synthetic binding task to > 0.8 held-out
  accuracy in well under a minute on two shared CPU cores (tests/test_vla_model.py).
* `cpu` is the committed checkpoint's model (trained on the shared 2-core VM within its 60-minute budget):
  32 x 32 views, a third 32-channel convolution, 64-wide tokens and three fusion layers (about 0.24 M
  parameters, 1 MB in float32); proposals/vla/checkpoints/README.md says how it was trained.
* `gpu` is the model of the paper's runs: 64 x 64 views (a 2 mm fixture shift spans about 5 wrist pixels
  there, 2.5 at 32 x 32: envs.camera --shift-pixels), 32/48/64/64-channel convolutions, 128-wide tokens,
  2 language and 4 fusion layers (about 1.3 M parameters, 5 MB in float32: a committed checkpoint stays
  under the 10 MB limit, checked by a test).

Input scales. Wrench components enter as `asinh(w / scale)` (N, N m), linear near zero and logarithmic past
the scale, so a 40 N press and a 0.3 N touch are both resolved; believed port positions relative to the tool
tip enter twice, `/ coarse_length_m` (where the layout is) and `asinh(/ fine_length_m)` (the last
millimetres, where the stage goals are); depth enters as log-depth, centred per image (shape) and absolute
(distance); RGB as `rgb / 255 - 0.5`.
"""

from __future__ import annotations

import dataclasses
import json
import math

from envs.language import MAX_TOKENS, VOCABULARY
from paco_jax.constants import REGIMES, Stage

NUM_SLOTS = 6  # port slots of the workcell's nominal layout (envs.language.COLOURS: at most 6 ports)
NUM_STAGES = len(Stage)  # APPROACH, ALIGN, INSERT, DONE
NUM_REGIMES = len(REGIMES)  # soft, medium, stiff
VOCABULARY_SIZE = len(VOCABULARY)
TOKEN_LENGTH = MAX_TOKENS
EMBEDDING_DIM = 384  # all-MiniLM-L6-v2
CAMERAS = ("overview", "wrist")


def _fail(owner: str, name: str, limit: str, value):
    raise ValueError(f"{owner}.{name} must be {limit}, got {value!r}")


def _positive_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 1


def _positive_real(value) -> bool:
    return (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            and value > 0)


@dataclasses.dataclass(frozen=True)
class VLAConfig:
    """The network. Resolutions are (height, width) in pixels; lengths in m; `conv` lists (channels, stride)
    of 3 x 3 convolutions per camera (one encoder per camera, not shared: the views differ in scale)."""

    overview_size: tuple = (32, 32)
    wrist_size: tuple = (32, 32)
    conv: tuple = ((16, 2), (32, 1))
    glimpse: int = 3  # G: a G x G grid of bilinear samples around each slot's pixel
    glimpse_spacing: float = 1.0  # between samples, in feature-map pixels
    width: int = 48  # token width d
    heads: int = 4
    language_layers: int = 1
    fusion_layers: int = 2
    mlp_ratio: int = 2
    layer_norm_eps: float = 1e-5
    # input scales (see the module docstring)
    force_scale_n: float = 2.0
    torque_scale_nm: float = 0.1
    pose_length_m: float = 0.05
    pose_angle_rad: float = 0.05
    coarse_length_m: float = 0.05
    fine_length_m: float = 0.001
    depth_contrast: float = 10.0  # centred log-depth gain (10: a 10% depth step -> ~1)
    frames_age_scale_s: float = 0.1
    # whether the frames' age enters the model: off where every training row's frames are fresh (the
    # simulator's rows are taken at camera ticks, age 0), so an age it never saw cannot move it at 50 Hz
    use_frames_age: bool = True

    def __post_init__(self):
        owner = "VLAConfig"
        for name in ("overview_size", "wrist_size"):
            value = getattr(self, name)
            if not (isinstance(value, tuple) and len(value) == 2 and all(_positive_int(v) and v >= 4 for v in value)):
                _fail(owner, name, "a (height, width) tuple of integers >= 4", value)
        if not (isinstance(self.conv, tuple) and self.conv and all(
                isinstance(layer, tuple) and len(layer) == 2 and _positive_int(layer[0]) and layer[1] in (1, 2)
                for layer in self.conv)):
            _fail(owner, "conv", "a non-empty tuple of (channels >= 1, stride 1 or 2) pairs", self.conv)
        for name in ("glimpse", "width", "heads", "mlp_ratio"):
            if not _positive_int(getattr(self, name)):
                _fail(owner, name, "an integer >= 1", getattr(self, name))
        for name in ("language_layers", "fusion_layers"):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 0):
                _fail(owner, name, "an integer >= 0", value)
        if not isinstance(self.use_frames_age, bool):
            _fail(owner, "use_frames_age", "a bool", self.use_frames_age)
        if self.fusion_layers < 1:
            _fail(owner, "fusion_layers", "an integer >= 1 (the heads read the fused tokens)", self.fusion_layers)
        if self.width % self.heads:
            _fail(owner, "heads", f"a divisor of width = {self.width}", self.heads)
        for name in ("glimpse_spacing", "layer_norm_eps", "force_scale_n", "torque_scale_nm", "pose_length_m",
                     "pose_angle_rad", "coarse_length_m", "fine_length_m", "depth_contrast", "frames_age_scale_s"):
            if not _positive_real(getattr(self, name)):
                _fail(owner, name, "a finite number > 0", getattr(self, name))
        for (height, width), name in ((self.overview_size, "overview_size"), (self.wrist_size, "wrist_size")):
            if min(height, width) < self.stride:
                _fail(owner, name, f"at least the total stride {self.stride} on each side", (height, width))

    @property
    def stride(self) -> int:
        """How many input pixels one feature-map pixel spans."""
        return math.prod(stride for _, stride in self.conv)

    @property
    def feature_channels(self) -> int:
        return self.conv[-1][0]

    def feature_size(self, camera: str) -> tuple:
        """(height, width) of a camera's feature map (each stride-2 convolution halves, rounding up)."""
        height, width = self.image_size(camera)
        for _, stride in self.conv:
            height, width = (height + stride - 1) // stride, (width + stride - 1) // stride
        return height, width

    def image_size(self, camera: str) -> tuple:
        if camera not in CAMERAS:
            raise ValueError(f"camera must be one of {CAMERAS}, got {camera!r}")
        return self.overview_size if camera == "overview" else self.wrist_size

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "VLAConfig":
        fields = json.loads(text)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(fields) - known)
        if unknown:
            raise ValueError(f"VLAConfig.from_json: unknown fields {unknown}")
        as_tuple = lambda v: tuple(as_tuple(x) for x in v) if isinstance(v, list) else v  # noqa: E731
        return cls(**{name: as_tuple(value) for name, value in fields.items()})


@dataclasses.dataclass(frozen=True)
class LossWeights:
    """Weights of the loss terms (sum of weight x mean term).

    Binding and validity weigh most (1.0): they decide which port the arm goes to and whether it goes at all,
    and the gate can check neither. Shift is a smooth-L1 in millimetres with a 1 mm knee (quadratic below the
    chamfer's capture range, linear past it), weight 1.0, so a 1 mm error costs what a confident wrong binding
    costs at logit margin ~1. Regime, stage and recovery (0.5 each) are checked again downstream: the shield
    projects any schedule into its box and the governor watches the force whatever the cue says.
    """

    binding: float = 1.0
    valid: float = 1.0
    shift: float = 1.0
    regime: float = 0.5
    stage: float = 0.5
    recovery: float = 0.5
    shift_knee_mm: float = 1.0

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
                    and value >= 0):
                _fail("LossWeights", field.name, "a finite number >= 0", value)
        if self.shift_knee_mm <= 0:
            _fail("LossWeights", "shift_knee_mm", "> 0", self.shift_knee_mm)


@dataclasses.dataclass(frozen=True)
class TrainSettings:
    """The recipe: AdamW (decoupled weight decay on matrices and kernels only), linear warm-up over
    `warmup_steps` then cosine decay to `final_lr_fraction` of `learning_rate` at `steps`."""

    steps: int = 400
    batch_size: int = 64
    learning_rate: float = 3e-3
    final_lr_fraction: float = 0.05
    warmup_steps: int = 30
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    val_every: int = 100
    val_batches: int = 4  # held-out batches per validation (all of the split where it is smaller)
    val_fraction: float = 0.1  # where the data has no "val" rows: this share of the train instances
    losses: LossWeights = LossWeights()

    def __post_init__(self):
        for name in ("steps", "batch_size", "val_every", "val_batches"):
            if not _positive_int(getattr(self, name)):
                _fail("TrainSettings", name, "an integer >= 1", getattr(self, name))
        if not (isinstance(self.warmup_steps, int) and 0 <= self.warmup_steps):
            _fail("TrainSettings", "warmup_steps", "an integer >= 0", self.warmup_steps)
        for name in ("learning_rate", "grad_clip"):
            if not _positive_real(getattr(self, name)):
                _fail("TrainSettings", name, "a finite number > 0", getattr(self, name))
        if not 0 <= self.final_lr_fraction <= 1:
            _fail("TrainSettings", "final_lr_fraction", "in [0, 1]", self.final_lr_fraction)
        if not 0 <= self.weight_decay < 1:
            _fail("TrainSettings", "weight_decay", "in [0, 1)", self.weight_decay)
        if not 0 < self.val_fraction < 1:
            _fail("TrainSettings", "val_fraction", "in (0, 1)", self.val_fraction)

    def learning_rate_at(self, step: int) -> float:
        """The learning rate of optimiser step `step` (0-based)."""
        if step < self.warmup_steps:
            return self.learning_rate * (step + 1) / self.warmup_steps
        span = max(self.steps - self.warmup_steps, 1)
        progress = min((step - self.warmup_steps) / span, 1.0)
        floor = self.final_lr_fraction
        return self.learning_rate * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress)))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


PRESETS = {
    "tiny": (VLAConfig(), TrainSettings(steps=400, batch_size=32, learning_rate=3e-3, warmup_steps=30,
                                        val_every=100)),
    "cpu": (VLAConfig(conv=((16, 2), (32, 1), (32, 1)), width=64, heads=4, language_layers=1, fusion_layers=3,
                      mlp_ratio=2),
            TrainSettings(steps=3000, batch_size=64, learning_rate=2e-3, warmup_steps=150, val_every=250)),
    "gpu": (VLAConfig(overview_size=(64, 64), wrist_size=(64, 64), conv=((32, 1), (48, 2), (64, 1), (64, 2)),
                      glimpse=3, glimpse_spacing=1.0, width=128, heads=4, language_layers=2, fusion_layers=4,
                      mlp_ratio=4),
            TrainSettings(steps=30000, batch_size=256, learning_rate=1e-3, warmup_steps=1000, val_every=1000,
                          val_batches=16)),
}


def preset(name: str, **resolution) -> tuple:
    """(VLAConfig, TrainSettings) of preset `name`; `resolution` (overview_size=, wrist_size=) replaces its
    image sizes (the data's resolution decides them)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {sorted(PRESETS)}")
    unknown = sorted(set(resolution) - {"overview_size", "wrist_size"})
    if unknown:
        raise ValueError(f"preset({name!r}): only overview_size and wrist_size may be replaced, got {unknown}")
    config, settings = PRESETS[name]
    return dataclasses.replace(config, **{k: tuple(v) for k, v in resolution.items()}), settings
