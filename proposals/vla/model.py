"""The learned vision-language proposal model (the "VLA" of PaCo-VLA), in torch: what it sees, how, what it says.

Owns `ProposalModel` (inputs: the dict of `data.input_spec`, batch-first; outputs: `OUTPUT_FIELDS`),
`proposal_loss` (the weighted loss of `config.LossWeights` and its parts), the feature functions it is built
from (`image_channels`, `bilinear_sample`, `glimpse_points`, `slot_geometry`, `proprio_features`) and
`decay_groups` (AdamW parameter groups), `to_torch_inputs` and `load_model` (from a checkpoint). `jax_model.py` is the same forward pass in JAX, name for name.
Nothing here reads files; training is `train.py`, checkpoints `checkpoint.py`.

What it sees is only what a robot senses: the two camera views (RGB-D), the instruction (its word ids and
the frozen MiniLM sentence vector), the wrench, the tip pose, the committed stage and binding, how old the
frames are, and the workcell's nominal layout (which slots hold a port, where it believes they are, and where
those believed mouths fall in each image).

Design, and why:

* Vision, trained from scratch (no pretrained weights can be had): one small convolution stack per camera
  (3 x 3, GELU, no normalisation layers so that train and eval behave alike and the JAX port has no running
  statistics) over RGB and two depth channels (log-depth centred per image: the relief of blocks, holes and
  connector; and log-depth itself: how far). The views differ in scale (the overview sees the whole layout
  at a few pixels per port, the wrist camera a quarter of one block), so they do not share weights.
* Slot-indexed perception: for each of the 6 slots, a G x G glimpse of bilinear samples of the feature map
  around the slot's projected NOMINAL pixel, in each view. This ties what the camera sees to a slot index
  without the network having to find the ports, and it makes the model equivariant to permuting slots
  (slot indices carry no meaning: tested). A port the camera sees away from its nominal pixel (a moved
  fixture) shows as an asymmetric glimpse: that is what the shift head reads.
* Slot tokens: glimpse features of both views + the slot's geometry (normalised pixel coordinates, whether
  they are inside each image, the believed mouth relative to the tip at a coarse and a fine scale) + whether
  the layout says a port is there and whether it is the committed binding.
* Language, both ways, because the frozen sentence encoder hardly tells "left of" from "right of"
  (`proposals.sentence_embeddings`, measured margins): a small learned transformer over the instruction's
  word ids (embedding + learned positions), and the 384-d MiniLM vector projected to one token.
* Fusion: one pre-norm transformer over [summary, proprioception, sentence, overview, wrist, 6 slots,
  36 words] (padding words masked as keys), with a learned type embedding per kind of token. Self-attention
  among slots and words is what relations ("the port left of the red one", "the second from the right")
  need: a slot token can look at its neighbours' colours and positions and at the words.
* Heads: binding logits from each slot token (absent slots masked to -inf); regime, stage, recovery and
  validity from the summary token; the shift per slot in millimetres, read out at the bound slot as the
  softmax(binding)-weighted sum (so the correction comes from the port the model binds), in metres.

Sizes are the presets' (`config.py`, with the reasons). Float32 throughout.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from proposals.vla.checkpoint import load_weights
from proposals.vla.config import (CAMERAS, EMBEDDING_DIM, NUM_REGIMES, NUM_SLOTS, NUM_STAGES, TOKEN_LENGTH,
                                  VOCABULARY_SIZE, LossWeights, VLAConfig)

OUTPUT_FIELDS = ("binding_logits", "regime_logits", "stage_logits", "recovery_logit", "valid_logit", "shift")
TOKEN_TYPES = ("summary", "proprio", "sentence", "overview", "wrist", "slot", "word")
SLOT_GEOMETRY = 12  # per slot: 2 x (pixel x, y, inside) + 3 coarse + 3 fine
PROPRIO = 6 + 6 + NUM_STAGES + 1 + 1 + 1  # wrench, pose, stage one-hot, has binding, goal reached, frames age
MIN_DEPTH_M = 1e-3


# ------------------------------------------------------------------------------------------ feature functions


def image_channels(rgb: torch.Tensor, depth: torch.Tensor, config: VLAConfig) -> torch.Tensor:
    """(N, 5, H, W): rgb / 255 - 0.5, centred log-depth x `depth_contrast` (clipped to +-5), log-depth / 3."""
    colour = rgb.to(torch.float32).permute(0, 3, 1, 2) / 255.0 - 0.5
    log_depth = torch.log(torch.clamp(depth, min=MIN_DEPTH_M))
    centred = log_depth - log_depth.mean(dim=(1, 2), keepdim=True)
    relief = torch.clamp(centred * config.depth_contrast, -5.0, 5.0)
    return torch.cat([colour, relief[:, None], log_depth[:, None] / 3.0], dim=1)


def bilinear_sample(features: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """(N, S, C) bilinear samples of `features` (N, C, Hf, Wf) at continuous feature-pixel coordinates
    `points` (N, S, 2) = (column, row), pixel c spanning [c, c + 1); zero outside the map."""
    N, C, Hf, Wf = features.shape
    x = points[..., 0] - 0.5
    y = points[..., 1] - 0.5
    x0, y0 = torch.floor(x), torch.floor(y)
    flat = features.reshape(N, C, Hf * Wf)
    out = features.new_zeros(N, points.shape[1], C)
    for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
        xi, yi = x0 + dx, y0 + dy
        weight = (1 - torch.abs(x - xi)) * (1 - torch.abs(y - yi))
        inside = (xi >= 0) & (xi <= Wf - 1) & (yi >= 0) & (yi <= Hf - 1)
        index = (torch.clamp(yi, 0, Hf - 1) * Wf + torch.clamp(xi, 0, Wf - 1)).to(torch.int64)
        gathered = torch.gather(flat, 2, index[:, None, :].expand(N, C, index.shape[1]))  # (N, C, S)
        out = out + (gathered * (weight * inside)[:, None, :]).permute(0, 2, 1)
    return out


def glimpse_offsets(config: VLAConfig) -> list:
    """The G x G (dx, dy) offsets of a glimpse, in feature pixels, row-major."""
    G = config.glimpse
    steps = [(i - (G - 1) / 2) * config.glimpse_spacing for i in range(G)]
    return [(dx, dy) for dy in steps for dx in steps]


def glimpse_points(slot_pixels: torch.Tensor, image_size: tuple, feature_size: tuple,
                   config: VLAConfig) -> torch.Tensor:
    """(N, 6 G^2, 2) feature-map coordinates of every slot's glimpse (slot-major)."""
    (H, W), (Hf, Wf) = image_size, feature_size
    scale = torch.tensor([Wf / W, Hf / H], dtype=slot_pixels.dtype, device=slot_pixels.device)
    centre = slot_pixels * scale  # (N, 6, 2)
    offsets = torch.tensor(glimpse_offsets(config), dtype=slot_pixels.dtype, device=slot_pixels.device)
    return (centre[:, :, None, :] + offsets[None, None]).reshape(slot_pixels.shape[0], -1, 2)


def slot_geometry(inputs: dict, config: VLAConfig) -> torch.Tensor:
    """(N, 6, 12): per view the slot pixel in [-1, 1] across the image (clipped to +-2) and whether it is
    inside; the believed mouth relative to the tip, / coarse_length_m and asinh(/ fine_length_m)."""
    parts = []
    for camera in CAMERAS:
        H, W = config.image_size(camera)
        pixels = inputs[f"{camera}_slot_pixels"]
        size = torch.tensor([W, H], dtype=pixels.dtype, device=pixels.device)
        unit = pixels / size * 2 - 1
        inside = ((unit > -1) & (unit < 1)).all(dim=-1, keepdim=True).to(pixels.dtype)
        parts += [torch.clamp(unit, -2.0, 2.0), inside]
    relative = inputs["believed_ports"]
    parts += [relative / config.coarse_length_m, torch.asinh(relative / config.fine_length_m)]
    return torch.cat(parts, dim=-1)


def proprio_features(inputs: dict, config: VLAConfig) -> torch.Tensor:
    """(N, 20): asinh-scaled wrench, scaled pose, stage one-hot, whether a binding is committed, whether the
    reference is at the stage's goal, frames age (0 where `use_frames_age` is off)."""
    wrench = inputs["wrench"]
    scale = torch.tensor([config.force_scale_n] * 3 + [config.torque_scale_nm] * 3, dtype=wrench.dtype,
                         device=wrench.device)
    pose = inputs["pose"]
    pose_scale = torch.tensor([config.pose_length_m] * 3 + [config.pose_angle_rad] * 3, dtype=pose.dtype,
                              device=pose.device)
    stage = F.one_hot(torch.clamp(inputs["stage"].to(torch.int64), 0, NUM_STAGES - 1), NUM_STAGES).to(wrench.dtype)
    bound = (inputs["binding"] >= 0).to(wrench.dtype)[:, None]
    goal = inputs["goal_reached"].to(wrench.dtype)[:, None]
    age = torch.clamp(inputs["frames_age_s"] / config.frames_age_scale_s, 0.0, 10.0)[:, None]
    age = age if config.use_frames_age else torch.zeros_like(age)
    return torch.cat([torch.asinh(wrench / scale), pose / pose_scale, stage, bound, goal, age], dim=-1)


# --------------------------------------------------------------------------------------------------- modules


class ConvEncoder(nn.Module):
    """One camera's stack of 3 x 3 convolutions (GELU after each): a feature map and its mean."""

    def __init__(self, config: VLAConfig):
        super().__init__()
        layers, channels = [], 5
        for out_channels, stride in config.conv:
            layers.append(nn.Conv2d(channels, out_channels, 3, stride=stride, padding=1))
            channels = out_channels
        self.convs = nn.ModuleList(layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for conv in self.convs:
            x = F.gelu(conv(x))
        return x


class Attention(nn.Module):
    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
        """`key_mask` (N, T) bool: True where a token may be attended to."""
        N, T, D = x.shape
        q, k, v = self.qkv(x).reshape(N, T, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)
        bias = torch.where(key_mask, 0.0, -1e9).to(x.dtype)[:, None, None, :]
        scores = q @ k.transpose(-1, -2) / math.sqrt(D // self.heads) + bias
        mixed = torch.softmax(scores, dim=-1) @ v  # (N, heads, T, hd)
        return self.out(mixed.transpose(1, 2).reshape(N, T, D))


class Block(nn.Module):
    """Pre-norm transformer block: x + attention(norm(x)), then x + MLP(norm(x)) (GELU)."""

    def __init__(self, config: VLAConfig):
        super().__init__()
        width = config.width
        self.norm1 = nn.LayerNorm(width, eps=config.layer_norm_eps)
        self.attention = Attention(width, config.heads)
        self.norm2 = nn.LayerNorm(width, eps=config.layer_norm_eps)
        self.fc1 = nn.Linear(width, config.mlp_ratio * width)
        self.fc2 = nn.Linear(config.mlp_ratio * width, width)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
        x = x + self.attention(self.norm1(x), key_mask)
        return x + self.fc2(F.gelu(self.fc1(self.norm2(x))))


class ProposalModel(nn.Module):
    """The proposal model (see the module docstring). `forward(inputs) -> outputs`, both dicts."""

    def __init__(self, config: VLAConfig):
        super().__init__()
        self.config = config
        d = config.width
        C, G2 = config.feature_channels, config.glimpse ** 2
        self.encoders = nn.ModuleDict({camera: ConvEncoder(config) for camera in CAMERAS})
        self.glimpse = nn.ModuleDict({camera: nn.Linear(C * G2, d) for camera in CAMERAS})
        self.pooled = nn.ModuleDict({camera: nn.Linear(C, d) for camera in CAMERAS})
        self.slot_geometry = nn.Linear(SLOT_GEOMETRY + 2, d)  # + present, committed
        self.proprio = nn.Linear(PROPRIO, d)
        self.sentence = nn.Linear(EMBEDDING_DIM, d)
        self.word = nn.Embedding(VOCABULARY_SIZE, d)
        self.position = nn.Parameter(torch.zeros(TOKEN_LENGTH, d))
        self.types = nn.Parameter(torch.zeros(len(TOKEN_TYPES), d))
        self.language = nn.ModuleList(Block(config) for _ in range(config.language_layers))
        self.fusion = nn.ModuleList(Block(config) for _ in range(config.fusion_layers))
        self.norm = nn.LayerNorm(d, eps=config.layer_norm_eps)
        self.binding_head = nn.Linear(d, 1)
        self.shift_head = nn.Linear(d, 3)
        self.summary_head = nn.Linear(d, NUM_REGIMES + NUM_STAGES + 2)
        nn.init.normal_(self.position, std=0.02)
        nn.init.normal_(self.types, std=0.02)
        nn.init.normal_(self.word.weight, std=0.02)

    def forward(self, inputs: dict) -> dict:
        config = self.config
        N = inputs["wrench"].shape[0]
        slot = torch.zeros(N, NUM_SLOTS, config.width, dtype=torch.float32, device=inputs["wrench"].device)
        views = []
        for camera in CAMERAS:
            features = self.encoders[camera](image_channels(inputs[f"{camera}_rgb"], inputs[f"{camera}_depth"],
                                                            config))
            Hf, Wf = features.shape[-2:]
            points = glimpse_points(inputs[f"{camera}_slot_pixels"], config.image_size(camera), (Hf, Wf), config)
            sampled = bilinear_sample(features, points).reshape(N, NUM_SLOTS, -1)  # slot-major, (g, C) inner
            slot = slot + self.glimpse[camera](sampled)
            views.append(self.pooled[camera](features.mean(dim=(2, 3))))
        present = inputs["port_present"]
        committed = F.one_hot(torch.clamp(inputs["binding"].to(torch.int64), 0, NUM_SLOTS - 1), NUM_SLOTS)
        committed = committed * (inputs["binding"] >= 0)[:, None]
        flags = torch.stack([present.to(torch.float32), committed.to(torch.float32)], dim=-1)
        slot = slot + self.slot_geometry(torch.cat([slot_geometry(inputs, config), flags], dim=-1))

        tokens = inputs["instruction_tokens"].to(torch.int64)
        words = self.word(tokens) + self.position[None]
        word_mask = tokens != 0
        for block in self.language:
            words = block(words, word_mask)
        sentence = self.sentence(inputs["instruction_embedding"])

        types = self.types
        summary = types[0].expand(N, -1)
        sequence = torch.cat([
            summary[:, None], (self.proprio(proprio_features(inputs, config)) + types[1])[:, None],
            (sentence + types[2])[:, None], (views[0] + types[3])[:, None], (views[1] + types[4])[:, None],
            slot + types[5], words + types[6]], dim=1)
        mask = torch.cat([torch.ones(N, 5 + NUM_SLOTS, dtype=torch.bool, device=tokens.device), word_mask], dim=1)
        for block in self.fusion:
            sequence = block(sequence, mask)
        sequence = self.norm(sequence)
        summary_out, slot_out = sequence[:, 0], sequence[:, 5:5 + NUM_SLOTS]

        binding = self.binding_head(slot_out)[..., 0]
        binding = torch.where(present, binding, torch.full_like(binding, -math.inf))
        weights = torch.softmax(torch.where(present, binding, torch.full_like(binding, -1e30)), dim=-1)
        weights = weights * present
        shift_mm = (weights[..., None] * self.shift_head(slot_out)).sum(dim=1)
        heads = self.summary_head(summary_out)
        return {"binding_logits": binding, "regime_logits": heads[:, :NUM_REGIMES],
                "stage_logits": heads[:, NUM_REGIMES:NUM_REGIMES + NUM_STAGES],
                "recovery_logit": heads[:, -2], "valid_logit": heads[:, -1], "shift": shift_mm / 1000.0}


# ------------------------------------------------------------------------------------------------------ loss


def proposal_loss(outputs: dict, labels: dict, weights: LossWeights) -> tuple:
    """(total, parts): CE binding (valid rows only), CE regime and stage, BCE recovery and valid, smooth-L1 of
    the shift in mm (valid rows only; knee `shift_knee_mm`); total = sum of weight x part."""
    valid = labels["valid"].to(torch.bool)
    valid_count = valid.sum().clamp(min=1)
    target = torch.clamp(labels["target_slot"].to(torch.int64), 0, NUM_SLOTS - 1)
    binding_logits = torch.where(torch.isfinite(outputs["binding_logits"]), outputs["binding_logits"],
                                 torch.full_like(outputs["binding_logits"], -1e4))
    binding = (F.cross_entropy(binding_logits, target, reduction="none") * valid).sum() / valid_count
    shift_error = F.smooth_l1_loss(outputs["shift"] * 1000.0, labels["shift"] * 1000.0, reduction="none",
                                   beta=weights.shift_knee_mm).sum(dim=-1)
    parts = {
        "binding": binding,
        "regime": F.cross_entropy(outputs["regime_logits"], labels["regime"].to(torch.int64)),
        "stage": F.cross_entropy(outputs["stage_logits"], labels["next_stage"].to(torch.int64)),
        "recovery": F.binary_cross_entropy_with_logits(outputs["recovery_logit"], labels["recovery"].to(torch.float32)),
        "valid": F.binary_cross_entropy_with_logits(outputs["valid_logit"], labels["valid"].to(torch.float32)),
        "shift": (shift_error * valid).sum() / valid_count,
    }
    total = sum(getattr(weights, name) * value for name, value in parts.items())
    return total, parts


def decay_groups(model: nn.Module, weight_decay: float) -> list:
    """AdamW groups: decay on matrices and kernels (ndim >= 2) except embeddings and learned token tables."""
    decay, no_decay = [], []
    for name, parameter in model.named_parameters():
        table = name in ("position", "types") or name.startswith("word.")
        (decay if parameter.ndim >= 2 and not table else no_decay).append(parameter)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def to_torch_inputs(batch: dict, device) -> dict:
    """A numpy batch (data.py's arrays) as torch tensors on `device`, dtypes kept (bool, int32, uint8...)."""
    return {name: torch.from_numpy(value).to(device, non_blocking=True) for name, value in batch.items()}


def load_model(path, device="cpu") -> ProposalModel:
    """The `ProposalModel` of a checkpoint (`checkpoint.py`), in eval mode on `device`."""
    config, weights, _ = load_weights(path)
    model = ProposalModel(config)
    model.load_state_dict({name: torch.from_numpy(array) for name, array in weights.items()}, strict=True)
    return model.to(device).eval()
