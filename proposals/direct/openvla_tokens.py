"""OpenVLA's action-token interface (Kim, Pertsch, Karamcheti, et al.: "OpenVLA: An Open-Source
Vision-Language-Action Model", CoRL 2024), on a small vision-language transformer trained from scratch.

Owns `OpenVLAConfig`, `PRESETS`, `ActionTokenizer` and `OpenVLATokens`.

As published (the interface):
* each action dimension is normalised by the 1st and 99th percentiles of the training actions to [-1, 1]
  (values outside clipped) and discretised into 256 uniform bins; an action is 6 tokens (no gripper here);
* a decoder-only (causal) language model reads [image patch tokens, instruction tokens] and predicts the
  action tokens autoregressively, trained with teacher forcing and cross-entropy on the action tokens only;
  at inference greedy decoding (argmax), each token fed back, one action per query, at the VLA's rate;
* vision: patch features projected into the language model's width by a 2-layer GELU MLP (Prismatic's
  projector); Llama-style blocks: RMSNorm, SwiGLU MLP, pre-norm; the model embeds instruction words with its
  own token table (an LM tokenises and embeds its prompt itself).

Deviations, and why:
* scale: the 7B Llama 2 backbone with DINOv2 + SigLIP (about 7.5e9 parameters, pre-trained) -> a 2-6 layer
  transformer of width 64-256 trained from scratch; the vision encoder is an early-convolution patch stem
  (32/64 px, depth channel included) instead of two ViTs at 224 px;
* vocabulary: the action tokens are 256 dedicated embeddings with a 256-way output head, instead of
  overwriting the 256 least-used Llama tokens and decoding with the full-vocabulary head; greedy decoding
  over the action bins only is what OpenVLA's decoding amounts to once the model emits action tokens;
* bins: 256 uniform bins of [-1, 1] with their centres (the paper's description); the released tokenizer
  uses 256 edges, so 255 usable bins;
* proprio: one token (linear map of the z-scored wrench, pose, time, stage) after the image tokens:
  OpenVLA sees no proprio, this task is force-sensitive and every policy here gets the same observation;
* prompt: instead of "In: What action should the robot take to {instruction}?\\nOut:" the instruction's own
  word ids followed by one learned begin-of-action token; padding ids are hidden from attention;
* learned absolute positions instead of rotary embeddings; no KV cache (6 full passes per query);
* targets: the `cpu` preset trains on ordinal label smoothing (`label_smoothing_bins` = 4: a discretised
  Gaussian of 4 bins' standard deviation around the target bin instead of the one-hot; published: one-hot).
  From scratch the 256-way head otherwise learns the bins' order from single hits only: on the synthetic
  task (ci preset, 600 steps) the held-out MSE went from 2.07x the mean predictor's (one-hot) to 1.86x
  (2 bins) and 1.66x (8 bins). Decoding is unchanged: greedy, one bin per dimension;
* training: AdamW with warm-up and cosine decay at 1e-3 (CI/CPU) or 3e-4 (GPU), not 2e-5 constant at
  batch 2048 on 64 A100s.

Scale: about 7.5e9 parameters published (7B Llama 2 + ~0.6B vision, OpenVLA paper); `scale_factor()` =
ours / 7.5e9.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from torch import nn

from proposals.direct.base import DirectPolicy, ExecutionSpec, TrainSettings
from proposals.direct.common import ConvPatchStem, FiLM, TransformerBlock, images_to_float
from proposals.direct.data import DataShape, ObservationWindow, TrainingBatch, WindowSpec


@dataclasses.dataclass(frozen=True)
class OpenVLAConfig:
    bins: int = 256
    token_dim: int = 64
    layers: int = 3
    heads: int = 4
    mlp_ratio: float = 8.0 / 3.0  # SwiGLU hidden = 8/3 of the width (Llama's ratio)
    dropout: float = 0.0
    stem_widths: tuple = (16, 32, 64)
    coordinate_channels: bool = True  # CoordConv channels into the patch stem (see the deviations)
    use_film: bool = True  # FiLM the patch features by the instruction's mean word embedding (OpenVLA-OFT+)
    # Training targets: 0 = one-hot cross-entropy (published); s > 0 = a discretised Gaussian of standard
    # deviation s bins around the target bin (ordinal label smoothing, see the deviations).
    label_smoothing_bins: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "stem_widths", tuple(self.stem_widths))

        def fail(field, limit, value):
            raise ValueError(f"OpenVLAConfig.{field} must be {limit}, got {value!r}")

        if not (isinstance(self.bins, int) and self.bins >= 2):
            fail("bins", "an integer >= 2", self.bins)
        for field in ("token_dim", "layers", "heads"):
            if not (isinstance(getattr(self, field), int) and getattr(self, field) >= 1):
                fail(field, "an integer >= 1", getattr(self, field))
        if self.token_dim % self.heads:
            fail("token_dim", f"a multiple of heads = {self.heads}", self.token_dim)
        if not (0.0 <= self.label_smoothing_bins <= self.bins):
            fail("label_smoothing_bins", f"in [0, bins = {self.bins}]", self.label_smoothing_bins)


class ActionTokenizer:
    """Normalised actions in [-1, 1] <-> bin indices in [0, bins): uniform bins, decoded to their centres."""

    def __init__(self, bins: int = 256):
        self.bins = bins

    def encode(self, normalised: torch.Tensor) -> torch.Tensor:
        index = torch.floor((normalised.clamp(-1.0, 1.0) + 1.0) * (self.bins / 2.0))
        return index.clamp(0, self.bins - 1).to(torch.int64)

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        return (tokens.to(torch.float32) + 0.5) * (2.0 / self.bins) - 1.0


class OpenVLATokens(DirectPolicy):
    name = "openvla"
    config_class = OpenVLAConfig
    original_parameters = 7.5e9
    original_description = "OpenVLA 7B: Llama 2 7B + DINOv2/SigLIP vision (~7.5e9, OpenVLA paper)"

    def __init__(self, config: OpenVLAConfig, data_shape: DataShape):
        super().__init__(config, data_shape, proprio_normalisation="mean_std", action_normalisation="quantile")
        d = config.token_dim
        self.tokenizer = ActionTokenizer(config.bins)
        self.stem = ConvPatchStem(data_shape.image_channels, config.stem_widths, d, coordinates=config.coordinate_channels)
        self.projector = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, d))
        self.film = FiLM(d, d) if config.use_film else None
        patches = ((data_shape.image_height // self.stem.downsampling)
                   * (data_shape.image_width // self.stem.downsampling))
        self.image_token_count = data_shape.views * patches
        self.proprio_projection = nn.Linear(data_shape.proprio_dim, d)
        self.word_embedding = nn.Embedding(data_shape.vocabulary_size, d)
        self.action_embedding = nn.Embedding(config.bins, d)
        self.begin_action = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.prefix_length = self.image_token_count + 1 + data_shape.instruction_length + 1
        sequence = self.prefix_length + data_shape.action_dim - 1
        self.positions = nn.Parameter(torch.randn(1, sequence, d) * 0.02)
        self.blocks = nn.ModuleList([TransformerBlock(d, config.heads, config.mlp_ratio, config.dropout,
                                                      style="llama") for _ in range(config.layers)])
        self.final_norm = nn.RMSNorm(d)
        self.head = nn.Linear(d, config.bins)
        self.register_buffer("causal", torch.ones(sequence, sequence, dtype=torch.bool).tril(), persistent=False)

    @property
    def window_spec(self) -> WindowSpec:
        return WindowSpec(observation_horizon=1, action_offset=0, action_count=1)

    @property
    def execution(self) -> ExecutionSpec:
        return ExecutionSpec("receding", executed_steps=1, chunk_offset=0)

    def prefix(self, observation: ObservationWindow) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, prefix_length, d) embeddings [image patches, proprio, words, begin-action] and their key mask."""
        images = images_to_float(observation.images[:, -1])  # (B, V, C, H, W)
        batch = images.shape[0]
        patches = self.projector(self.stem(images.flatten(0, 1))[0]).reshape(batch, self.image_token_count, -1)
        words = self.word_embedding(observation.instruction_tokens)
        if self.film is not None:
            present = (observation.instruction_tokens != 0).unsqueeze(-1).to(words.dtype)
            language = (words * present).sum(1) / present.sum(1).clamp(min=1.0)
            patches = self.film(patches, language, channel_dim=-1)
        proprio = self.proprio_projection(self.normalised_proprio(observation)[:, -1])[:, None]
        tokens = torch.cat([patches, proprio, words, self.begin_action.expand(batch, -1, -1)], dim=1)
        visible = torch.ones(tokens.shape[:2], dtype=torch.bool, device=tokens.device)
        visible[:, self.image_token_count + 1:self.image_token_count + 1 + words.shape[1]] = \
            observation.instruction_tokens != 0
        return tokens, visible

    def action_logits(self, prefix, visible, action_tokens):
        """Logits (B, n + 1, bins) for the action tokens after the prefix and the first n given ones."""
        tokens = torch.cat([prefix, self.action_embedding(action_tokens)], dim=1)
        length = tokens.shape[1]
        visible = torch.cat([visible, torch.ones_like(action_tokens, dtype=torch.bool)], dim=1)
        attend = self.causal[:length, :length][None] & visible[:, None, :]
        tokens = tokens + self.positions[:, :length]
        for block in self.blocks:
            tokens = block(tokens, attend)
        return self.head(self.final_norm(tokens[:, self.prefix_length - 1:]))

    def loss(self, batch: TrainingBatch, generator: torch.Generator):
        self.check_observation(batch.observation)
        targets = self.tokenizer.encode(self.action_normaliser.normalise(batch.actions[:, 0]))  # (B, 6)
        prefix, visible = self.prefix(batch.observation)
        logits = self.action_logits(prefix, visible, targets[:, :-1])  # teacher forcing
        loss = F.cross_entropy(logits.flatten(0, 1), self.target_distribution(targets).flatten(0, 1))
        accuracy = (logits.argmax(-1) == targets).float().mean()
        return loss, {"cross_entropy": float(loss.detach()), "token_accuracy": float(accuracy)}

    def target_distribution(self, targets: torch.Tensor) -> torch.Tensor:
        """(..., bins) training targets of bin indices `targets`: one-hot, or with `label_smoothing_bins` = s
        > 0 the discretised Gaussian exp(-(k - target)^2 / (2 s^2)) over the bins k, normalised."""
        bins = self.config.bins
        if self.config.label_smoothing_bins == 0.0:
            return F.one_hot(targets, bins).to(torch.float32)
        k = torch.arange(bins, device=targets.device, dtype=torch.float32)
        distance = k - targets.unsqueeze(-1).to(torch.float32)
        weights = torch.exp(-0.5 * (distance / self.config.label_smoothing_bins) ** 2)
        return weights / weights.sum(-1, keepdim=True)

    @torch.no_grad()
    def predict_tokens(self, observation: ObservationWindow) -> torch.Tensor:
        prefix, visible = self.prefix(observation)
        tokens = torch.zeros(observation.batch_size, 0, dtype=torch.int64, device=prefix.device)
        for _ in range(self.data_shape.action_dim):
            next_token = self.action_logits(prefix, visible, tokens)[:, -1].argmax(-1, keepdim=True)
            tokens = torch.cat([tokens, next_token], dim=1)
        return tokens

    @torch.no_grad()
    def predict_chunk(self, observation: ObservationWindow, generator: torch.Generator | None = None):
        self.check_observation(observation)
        normalised = self.tokenizer.decode(self.predict_tokens(observation))
        return self.action_normaliser.denormalise(normalised)[:, None]


PRESETS = {
    "ci": (OpenVLAConfig(token_dim=64, layers=2, heads=4, stem_widths=(8, 16, 32)),
           TrainSettings(steps=600, batch_size=64, learning_rate=1e-3, weight_decay=0.0, schedule="cosine",
                         warmup_steps=50, grad_clip_norm=1.0, validate_every=100, validation_windows=128,
                         final_validation_windows=512)),
    "cpu": (OpenVLAConfig(token_dim=96, layers=4, heads=4, stem_widths=(16, 32, 64), label_smoothing_bins=4.0),
            TrainSettings(steps=8000, batch_size=64, learning_rate=1e-3, weight_decay=0.0, schedule="cosine",
                          warmup_steps=300, grad_clip_norm=1.0, validate_every=500)),
    "gpu": (OpenVLAConfig(token_dim=256, layers=6, heads=8, stem_widths=(32, 64, 128, 256)),
            TrainSettings(steps=8000, batch_size=256, learning_rate=3e-4, weight_decay=0.0, schedule="cosine",
                          warmup_steps=500, grad_clip_norm=1.0, validate_every=500)),
}
