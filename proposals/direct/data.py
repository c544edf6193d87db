"""The demonstration format of the direct learned-action policies, its shards and its training windows.

Owns the data interface between the simulator side (which records demonstrations) and the four policies:

* `Episode`: one demonstration, a sequence of steps recorded at the policy's rate (10 Hz by default for the
  action-chunking policies; the env runs its 250 Hz loop underneath). Per step:

  - `images` uint8 (V, H, W, 4): V camera views (wrist and overview), RGB plus a depth channel quantised to
    uint8 linearly over `ShardMetadata.depth_range_m` (0 = near, 255 = far or beyond); H = W = 32 in the CPU
    configurations, 64 in the GPU ones;
  - `instruction_embedding` float32 (384,): the frozen sentence embedding (all-MiniLM-L6-v2) of the
    instruction text;
  - `instruction_tokens` int32 (L,): word ids of the same text in a small vocabulary, 0 = padding;
  - `proprio` float32 (P,): measured wrench (6), TCP pose (6: position in m and small-angle rotation in
    rad), then a few scalars (time in trial, committed stage); raw units: every policy normalises it with
    statistics of its own training set (`proposals.direct.common.FeatureNormaliser`);
  - `action` float32 (6,): the end-effector delta pose (m, rad, task space) commanded for the next policy
    period.

* `ShardMetadata` and `save_shard` / `load_shards`: a shard is one `.npz` or `.safetensors` file holding
  several episodes as flat step arrays plus `episode_lengths`; its metadata (rate, depth range, names,
  vocabulary) travels as JSON inside the file. `load_shards` takes a list of paths and checks they agree.
* `DemonstrationSet`: the steps of all shards as flat tensors (on any device) with the episode bounds of
  every step, and `window(anchors, spec)`: the observation history and action targets around each anchor
  step, edge-padded inside its own episode with validity masks (`WindowSpec`, `TrainingBatch`).
* `ObservationWindow`: what a policy sees at one query (also built by `runner.py` at execution time), and
  `DataShape`: the sizes a policy is built for.

Held-out splits are made outside this module: callers pass train and validation shard lists.
This module must not know about any policy or about the simulator.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np
import torch

FORMAT_VERSION = 1
INSTRUCTION_EMBEDDING_DIM = 384  # all-MiniLM-L6-v2
ACTION_DIM = 6
IMAGE_CHANNELS = 4  # R, G, B, quantised depth
ACTION_NAMES = ("dx_m", "dy_m", "dz_m", "drx_rad", "dry_rad", "drz_rad")
DEFAULT_PROPRIO_NAMES = ("fx_n", "fy_n", "fz_n", "tx_nm", "ty_nm", "tz_nm",
                         "x_m", "y_m", "z_m", "rx_rad", "ry_rad", "rz_rad",
                         "time_in_trial", "committed_stage")
DEFAULT_VIEW_NAMES = ("wrist", "overview")
SHARD_SUFFIXES = (".npz", ".safetensors")
_ARRAY_KEYS = ("images", "instruction_embedding", "instruction_tokens", "proprio", "action", "episode_lengths")


class Episode(NamedTuple):
    """One demonstration of T steps; field shapes carry a leading T axis (see the module docstring)."""
    images: np.ndarray  # uint8 (T, V, H, W, 4)
    instruction_embedding: np.ndarray  # float32 (T, 384)
    instruction_tokens: np.ndarray  # int32 (T, L)
    proprio: np.ndarray  # float32 (T, P)
    action: np.ndarray  # float32 (T, 6)

    @property
    def num_steps(self) -> int:
        return int(self.action.shape[0])


def _check_array(where: str, name: str, value, dtype, shape_text: str, ndim: int):
    if not isinstance(value, np.ndarray):
        raise TypeError(f"{where}: {name} must be a numpy array of dtype {np.dtype(dtype).name} and shape "
                        f"{shape_text}, got {type(value).__name__}")
    if value.dtype != np.dtype(dtype) or value.ndim != ndim:
        raise ValueError(f"{where}: {name} must be {np.dtype(dtype).name} of shape {shape_text}, "
                         f"got {value.dtype.name} of shape {tuple(value.shape)}")


def validate_episode(episode: Episode, *, vocabulary_size: int | None = None, where: str = "episode") -> Episode:
    """Check dtypes, shapes, finiteness and token range; return the episode unchanged or raise naming the field."""
    _check_array(where, "images", episode.images, np.uint8, "(T, V, H, W, 4)", 5)
    _check_array(where, "instruction_embedding", episode.instruction_embedding, np.float32,
                 f"(T, {INSTRUCTION_EMBEDDING_DIM})", 2)
    _check_array(where, "instruction_tokens", episode.instruction_tokens, np.int32, "(T, L)", 2)
    _check_array(where, "proprio", episode.proprio, np.float32, "(T, P)", 2)
    _check_array(where, "action", episode.action, np.float32, f"(T, {ACTION_DIM})", 2)
    steps = episode.action.shape[0]
    if steps < 1:
        raise ValueError(f"{where}: an episode needs at least 1 step, got 0")
    for name in Episode._fields:
        if getattr(episode, name).shape[0] != steps:
            raise ValueError(f"{where}: {name} has {getattr(episode, name).shape[0]} steps, action has {steps}")
    if episode.images.shape[-1] != IMAGE_CHANNELS:
        raise ValueError(f"{where}: images must have {IMAGE_CHANNELS} channels (RGB + depth), "
                         f"got {episode.images.shape[-1]}")
    if episode.instruction_embedding.shape[1] != INSTRUCTION_EMBEDDING_DIM:
        raise ValueError(f"{where}: instruction_embedding must have {INSTRUCTION_EMBEDDING_DIM} values per step, "
                         f"got {episode.instruction_embedding.shape[1]}")
    if episode.action.shape[1] != ACTION_DIM:
        raise ValueError(f"{where}: action must have {ACTION_DIM} values per step, got {episode.action.shape[1]}")
    for name in ("instruction_embedding", "proprio", "action"):
        if not np.isfinite(getattr(episode, name)).all():
            raise ValueError(f"{where}: {name} contains non-finite values")
    tokens = episode.instruction_tokens
    if tokens.size and (tokens.min() < 0 or (vocabulary_size is not None and tokens.max() >= vocabulary_size)):
        raise ValueError(f"{where}: instruction_tokens must lie in [0, {vocabulary_size}), "
                         f"got [{tokens.min()}, {tokens.max()}]")
    return episode


@dataclasses.dataclass(frozen=True)
class ShardMetadata:
    """What a shard says about its steps; shards that are trained on together must agree on all but the
    vocabulary size (the largest is used)."""
    policy_rate_hz: float = 10.0
    depth_range_m: tuple = (0.0, 1.0)  # uint8 depth 0 -> near, 255 -> far (values beyond are clipped)
    view_names: tuple = DEFAULT_VIEW_NAMES
    proprio_names: tuple = DEFAULT_PROPRIO_NAMES
    vocabulary_size: int = 64  # instruction token ids lie in [0, vocabulary_size), 0 = padding
    instruction_embedding_model: str = "all-MiniLM-L6-v2"
    action_names: tuple = ACTION_NAMES
    format_version: int = FORMAT_VERSION

    def __post_init__(self):
        for name in ("depth_range_m", "view_names", "proprio_names", "action_names"):
            object.__setattr__(self, name, tuple(getattr(self, name)))

        def fail(field, limit, value):
            raise ValueError(f"ShardMetadata.{field} must be {limit}, got {value!r}")

        if not (isinstance(self.policy_rate_hz, (int, float)) and math.isfinite(self.policy_rate_hz)
                and self.policy_rate_hz > 0):
            fail("policy_rate_hz", "a finite number > 0", self.policy_rate_hz)
        near_far = self.depth_range_m
        if not (len(near_far) == 2 and all(math.isfinite(v) for v in near_far) and 0 <= near_far[0] < near_far[1]):
            fail("depth_range_m", "(near, far) with 0 <= near < far", self.depth_range_m)
        if not (isinstance(self.vocabulary_size, int) and self.vocabulary_size >= 2):
            fail("vocabulary_size", "an integer >= 2 (id 0 is padding)", self.vocabulary_size)
        if len(self.action_names) != ACTION_DIM:
            fail("action_names", f"{ACTION_DIM} names", self.action_names)
        if self.format_version != FORMAT_VERSION:
            fail("format_version", str(FORMAT_VERSION), self.format_version)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "ShardMetadata":
        fields = json.loads(text)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(fields) - known)
        if unknown:
            raise ValueError(f"ShardMetadata: unknown fields {unknown}")
        return cls(**fields)


def quantise_depth(depth_m: np.ndarray, depth_range_m: tuple) -> np.ndarray:
    """Depth in metres to the uint8 channel: linear over (near, far), clipped."""
    near, far = depth_range_m
    scaled = np.clip((np.asarray(depth_m, np.float64) - near) / (far - near), 0.0, 1.0)
    return np.round(scaled * 255.0).astype(np.uint8)


def save_shard(path, episodes: Sequence[Episode], metadata: ShardMetadata = ShardMetadata()) -> Path:
    """Write episodes to one shard (`.npz`, compressed, or `.safetensors`, chosen by the suffix)."""
    path = Path(path)
    if path.suffix not in SHARD_SUFFIXES:
        raise ValueError(f"save_shard: the shard path must end in one of {SHARD_SUFFIXES}, got {path.name!r}")
    if not episodes:
        raise ValueError("save_shard: no episodes to write")
    for index, episode in enumerate(episodes):
        validate_episode(episode, vocabulary_size=metadata.vocabulary_size, where=f"{path.name} episode {index}")
    first = episodes[0]
    for index, episode in enumerate(episodes[1:], start=1):
        for name in Episode._fields:
            if getattr(episode, name).shape[1:] != getattr(first, name).shape[1:]:
                raise ValueError(f"{path.name} episode {index}: {name} per-step shape "
                                 f"{getattr(episode, name).shape[1:]} differs from episode 0's "
                                 f"{getattr(first, name).shape[1:]}")
    if first.images.shape[1] != len(metadata.view_names):
        raise ValueError(f"{path.name}: images have {first.images.shape[1]} views, metadata names "
                         f"{len(metadata.view_names)} ({metadata.view_names})")
    if first.proprio.shape[1] != len(metadata.proprio_names):
        raise ValueError(f"{path.name}: proprio has {first.proprio.shape[1]} values, metadata names "
                         f"{len(metadata.proprio_names)}")
    arrays = {name: np.ascontiguousarray(np.concatenate([getattr(e, name) for e in episodes]))
              for name in Episode._fields}
    arrays["episode_lengths"] = np.asarray([e.num_steps for e in episodes], np.int64)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".npz":
        np.savez_compressed(path, metadata_json=np.asarray(metadata.to_json()), **arrays)
    else:
        from safetensors.numpy import save_file
        save_file(arrays, str(path), metadata={"paco_direct_metadata": metadata.to_json()})
    return path


def _read_shard(path: Path) -> tuple[dict, ShardMetadata]:
    if not path.is_file():
        raise FileNotFoundError(f"shard {str(path)!r} does not exist")
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as archive:
            missing = [k for k in _ARRAY_KEYS + ("metadata_json",) if k not in archive.files]
            if missing:
                raise ValueError(f"shard {path.name}: missing arrays {missing}")
            arrays = {k: archive[k] for k in _ARRAY_KEYS}
            metadata = ShardMetadata.from_json(str(archive["metadata_json"]))
    elif path.suffix == ".safetensors":
        from safetensors import safe_open
        with safe_open(str(path), framework="numpy") as handle:
            header = handle.metadata() or {}
            if "paco_direct_metadata" not in header:
                raise ValueError(f"shard {path.name}: no paco_direct_metadata in the safetensors header")
            missing = [k for k in _ARRAY_KEYS if k not in handle.keys()]
            if missing:
                raise ValueError(f"shard {path.name}: missing arrays {missing}")
            arrays = {k: handle.get_tensor(k) for k in _ARRAY_KEYS}
            metadata = ShardMetadata.from_json(header["paco_direct_metadata"])
    else:
        raise ValueError(f"shard {path.name}: the suffix must be one of {SHARD_SUFFIXES}")
    lengths = arrays["episode_lengths"]
    if lengths.ndim != 1 or lengths.size == 0 or lengths.min() < 1 or lengths.sum() != arrays["action"].shape[0]:
        raise ValueError(f"shard {path.name}: episode_lengths must be >= 1 and sum to the {arrays['action'].shape[0]} "
                         f"steps, got {lengths.tolist()[:8]}...")
    validate_episode(Episode(*(arrays[k] for k in Episode._fields)), vocabulary_size=metadata.vocabulary_size,
                     where=f"shard {path.name}")
    return arrays, metadata


def load_episodes(path) -> tuple[list[Episode], ShardMetadata]:
    """The episodes of one shard, split back out (for inspection and tests)."""
    arrays, metadata = _read_shard(Path(path))
    bounds = np.concatenate([[0], np.cumsum(arrays["episode_lengths"])])
    return [Episode(*(arrays[k][a:b] for k in Episode._fields)) for a, b in zip(bounds[:-1], bounds[1:])], metadata


def shard_digest(paths: Sequence) -> str:
    """SHA-256 over the bytes of the shards in the given order: identifies the exact training data."""
    digest = hashlib.sha256()
    for path in paths:
        digest.update(Path(path).name.encode() + b"\0")
        with open(path, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


@dataclasses.dataclass(frozen=True)
class DataShape:
    """The sizes a policy is built for (read off the training data, saved in the checkpoint)."""
    views: int
    image_height: int
    image_width: int
    proprio_dim: int
    instruction_length: int
    vocabulary_size: int
    embedding_dim: int = INSTRUCTION_EMBEDDING_DIM
    action_dim: int = ACTION_DIM
    image_channels: int = IMAGE_CHANNELS


@dataclasses.dataclass(frozen=True)
class WindowSpec:
    """Which steps around an anchor (the current step t) a policy trains on.

    Observations t - (observation_horizon - 1) ... t; actions t + action_offset ... t + action_offset +
    action_count - 1. Indices outside the anchor's episode are clamped to its first/last step (edge padding,
    as Diffusion Policy's sampler pads) and flagged invalid in the masks (as ACT's `is_pad`, Octo's pad masks).
    """
    observation_horizon: int
    action_offset: int
    action_count: int

    def __post_init__(self):
        if self.observation_horizon < 1 or self.action_count < 1:
            raise ValueError(f"WindowSpec needs observation_horizon >= 1 and action_count >= 1, got {self}")


class ObservationWindow(NamedTuple):
    """What a policy sees at one query, batched: raw units, history oldest first."""
    images: torch.Tensor  # uint8 (B, To, V, H, W, 4)
    proprio: torch.Tensor  # float32 (B, To, P), raw units
    observation_valid: torch.Tensor  # bool (B, To): False for padding before the episode's first step
    instruction_embedding: torch.Tensor  # float32 (B, 384)
    instruction_tokens: torch.Tensor  # int64 (B, L)

    @property
    def batch_size(self) -> int:
        return int(self.proprio.shape[0])


class TrainingBatch(NamedTuple):
    observation: ObservationWindow
    actions: torch.Tensor  # float32 (B, action_count, 6), raw units
    action_valid: torch.Tensor  # bool (B, action_count): False past the episode's end (or before its start)


class DemonstrationSet:
    """All steps of a list of shards as flat tensors, with each step's episode bounds."""

    def __init__(self, arrays: dict, metadata: ShardMetadata, paths: Sequence, device="cpu"):
        self.metadata = metadata
        self.paths = tuple(str(p) for p in paths)
        self.device = torch.device(device)
        to = lambda a, dtype=None: torch.as_tensor(a, dtype=dtype).to(self.device)
        self.images = to(arrays["images"])
        self.instruction_embedding = to(arrays["instruction_embedding"])
        self.instruction_tokens = to(arrays["instruction_tokens"], torch.int64)
        self.proprio = to(arrays["proprio"])
        self.action = to(arrays["action"])
        lengths = np.asarray(arrays["episode_lengths"], np.int64)
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        self.episode_lengths = lengths
        self.step_episode_start = to(np.repeat(starts, lengths))
        self.step_episode_last = to(np.repeat(starts + lengths - 1, lengths))

    @classmethod
    def from_shards(cls, paths: Sequence, device="cpu") -> "DemonstrationSet":
        if isinstance(paths, (str, Path)):
            raise TypeError("DemonstrationSet.from_shards takes a list of shard paths, got a single path")
        paths = [Path(p) for p in paths]
        if not paths:
            raise ValueError("DemonstrationSet.from_shards: the list of shard paths is empty")
        loaded = [_read_shard(p) for p in paths]
        first_arrays, first_meta = loaded[0]
        for path, (arrays, meta) in zip(paths[1:], loaded[1:]):
            differing = [f.name for f in dataclasses.fields(ShardMetadata) if f.name != "vocabulary_size"
                         and getattr(meta, f.name) != getattr(first_meta, f.name)]
            if differing:
                raise ValueError(f"shard {path.name}: metadata fields {differing} differ from {paths[0].name}'s")
            for key in ("images", "instruction_embedding", "instruction_tokens", "proprio", "action"):
                if arrays[key].shape[1:] != first_arrays[key].shape[1:]:
                    raise ValueError(f"shard {path.name}: {key} per-step shape {arrays[key].shape[1:]} differs from "
                                     f"{paths[0].name}'s {first_arrays[key].shape[1:]}")
        merged = {k: np.concatenate([a[k] for a, _ in loaded]) for k in _ARRAY_KEYS}
        metadata = dataclasses.replace(first_meta, vocabulary_size=max(m.vocabulary_size for _, m in loaded))
        return cls(merged, metadata, paths, device)

    @property
    def num_steps(self) -> int:
        return int(self.action.shape[0])

    @property
    def num_episodes(self) -> int:
        return int(self.episode_lengths.size)

    @property
    def shape(self) -> DataShape:
        _, views, height, width, _ = self.images.shape
        return DataShape(views=int(views), image_height=int(height), image_width=int(width),
                         proprio_dim=int(self.proprio.shape[1]),
                         instruction_length=int(self.instruction_tokens.shape[1]),
                         vocabulary_size=int(self.metadata.vocabulary_size))

    def window(self, anchors: torch.Tensor, spec: WindowSpec) -> TrainingBatch:
        """The training window of every anchor step (a 1-D tensor of flat step indices)."""
        anchors = anchors.to(self.device, torch.int64)
        start = self.step_episode_start[anchors][:, None]
        last = self.step_episode_last[anchors][:, None]
        observation_offsets = torch.arange(-(spec.observation_horizon - 1), 1, device=self.device)
        observation_index = anchors[:, None] + observation_offsets
        action_offsets = torch.arange(spec.action_offset, spec.action_offset + spec.action_count, device=self.device)
        action_index = anchors[:, None] + action_offsets
        observation = ObservationWindow(
            images=self.images[observation_index.clamp(start, last)],
            proprio=self.proprio[observation_index.clamp(start, last)],
            observation_valid=observation_index >= start,
            instruction_embedding=self.instruction_embedding[anchors],
            instruction_tokens=self.instruction_tokens[anchors],
        )
        return TrainingBatch(observation, self.action[action_index.clamp(start, last)],
                             (action_index >= start) & (action_index <= last))
